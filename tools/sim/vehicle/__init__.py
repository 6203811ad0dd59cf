"""Vehicle physics: parameters and presets, rotor + rigid-body dynamics, battery, wind, and
the true lumped parameters (hover linearisation) the identification should find.

Modules: ``params``, ``presets``, ``config``, ``dynamics`` (``Quadrotor``), ``battery``,
``wind``, ``lumped``, ``check``; ``layout`` holds the shared quad-X motor layout and mixer.
"""
