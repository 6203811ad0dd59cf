"""Training of the DNN-MRFT classifiers (``dynest train``; needs the ``train`` extra).

::

    identification.keyset   key-process set per box (cached)
        -> data.generate     simulated MRFT cycles, labelled by J to every key (numpy)
        -> model.train       small MLP, soft targets from J (torch)
        -> model.export_onnx ONNX + manifest (YAML) into identification/models/

Only :mod:`~dynest.tools.train.model` imports torch, and only when called.
"""
