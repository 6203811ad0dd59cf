"""The classifier network, its J-aware loss, training, and ONNX export (torch: optional extra).

Network: a 2-layer MLP on the 2 x 200 per-cycle features (400 inputs -> 256 -> 128 -> K,
ReLU, dropout 0.1), about 0.14 M weights. The original DNN-MRFT used 3000 and 1000 units on a
zero-padded 1 kHz input of about 2 x 2000 samples (16 M weights) for some hundreds of
classes; here the input is time-scale free (one cycle, 200 samples: the classes are
time-scale free) and the classes are a few dozen, so a network 100x smaller has the capacity
and trains in a minute on a CPU.

Loss: cross-entropy against *soft targets* from the joint cost of the training process to
every key, ``p_k ~ exp(-(J_k - 1) / temperature)``: a near-equivalent class (``J`` close to
the best) is barely penalised, a class whose controller would be poor (or unstable,
``J = inf``) gets no target mass.

Determinism: ``torch.manual_seed``, deterministic algorithms, one thread, a seeded
permutation per epoch.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["NetConfig", "soft_targets", "train", "export_onnx", "evaluate"]


@dataclass(frozen=True)
class NetConfig:
    hidden: tuple[int, ...] = (256, 128)
    dropout: float = 0.1
    epochs: int = 60
    batch: int = 256
    lr: float = 3e-3
    lr_decay: float = 0.7  # every lr_step epochs
    lr_step: int = 15
    weight_decay: float = 1e-5
    temperature: float = 0.03
    seed: int = 0


def soft_targets(j: NDArray[np.float64], temperature: float) -> NDArray[np.float32]:
    """Rows ``~ exp(-(J - 1) / T)``, normalised; ``J = inf`` gets 0."""
    best = np.min(j, axis=1, keepdims=True)
    with np.errstate(invalid="ignore"):
        z = np.where(np.isfinite(j), -(j - best) / temperature, -np.inf)
    w = np.exp(z)
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


def _torch():
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the extra
        raise ImportError("training needs the optional extra: pip install 'dynest[train]'"
                          ) from exc
    return torch


def _standardiser(x: NDArray[np.float32]):
    """Fixed per-input affine layer ``(x - mean) / std`` from the training set.

    Needed, not cosmetic: every normalised cycle is nearly the same sinusoid-like shape and
    the class information is a ~1 % deviation from it (per-input std ~0.009 against values
    of +/-1; the relay row is +/-1 everywhere without bias). Unstandardised, the MLP sat at
    the class prior (loss ~log K) even on noise-free data. The std is floored at a tenth of
    the median so constant inputs stay constant."""
    torch = _torch()
    flat = x.reshape(len(x), -1).astype(np.float64)
    mean, std = flat.mean(axis=0), flat.std(axis=0)
    std = np.maximum(std, 0.1 * np.median(std) + 1e-6)

    class Standardise(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32))
            self.register_buffer("scale", torch.tensor(1.0 / std, dtype=torch.float32))

        def forward(self, v):
            return (v - self.mean) * self.scale

    return Standardise()


def _net(n_in: int, n_out: int, cfg: NetConfig, x: NDArray[np.float32] | None = None):
    torch = _torch()
    layers: list = [torch.nn.Flatten()]
    if x is not None:
        layers.append(_standardiser(x))
    width = n_in
    for h in cfg.hidden:
        layers += [torch.nn.Linear(width, h), torch.nn.ReLU(), torch.nn.Dropout(cfg.dropout)]
        width = h
    layers.append(torch.nn.Linear(width, n_out))
    return torch.nn.Sequential(*layers)


def train(x: NDArray[np.float32], targets: NDArray[np.float32], cfg: NetConfig = NetConfig(),  # noqa: B008
          progress: Callable[[str], None] | None = None,
          validate: Callable[[object], str] | None = None):
    """Train on ``x (M, 2, L)`` against soft ``targets (M, K)``; returns the torch module."""
    torch = _torch()
    say = progress or (lambda _msg: None)
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    rng = np.random.default_rng(cfg.seed)
    net = _net(int(np.prod(x.shape[1:])), targets.shape[1], cfg, x)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_decay)
    xt = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    tt = torch.from_numpy(np.ascontiguousarray(targets, dtype=np.float32))
    t0 = time.perf_counter()
    for epoch in range(cfg.epochs):
        net.train()
        perm = torch.from_numpy(rng.permutation(len(xt)))
        total = 0.0
        for s in range(0, len(perm), cfg.batch):
            b = perm[s:s + cfg.batch]
            logp = torch.log_softmax(net(xt[b]), dim=1)
            loss = -(tt[b] * logp).sum(dim=1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(b)
        sched.step()
        if epoch % 5 == 4 or epoch == cfg.epochs - 1:
            extra = f", {validate(net)}" if validate is not None else ""
            say(f"epoch {epoch + 1}/{cfg.epochs}: loss {total / len(perm):.4f}{extra} "
                f"({time.perf_counter() - t0:.1f} s)")
    net.eval()
    return net


def predict(net, x: NDArray[np.float32]) -> NDArray[np.float32]:
    """Class probabilities of a trained torch module (eval mode)."""
    torch = _torch()
    net.eval()
    with torch.no_grad():
        return torch.softmax(net(torch.from_numpy(np.ascontiguousarray(x))), dim=1).numpy()


def evaluate(prob: NDArray, j_rows: NDArray, j_max: float = 1.10) -> dict[str, float]:
    """Accuracy (argmax = nearest key by J) and J-accuracy (``J(predicted) <= j_max``)."""
    pred = np.argmax(prob, axis=1)
    jp = j_rows[np.arange(len(pred)), pred]
    return {"samples": int(len(pred)),
            "accuracy": float(np.mean(pred == np.argmin(j_rows, axis=1))),
            "j_accuracy": float(np.mean(jp <= j_max)),
            "j_mean": float(np.mean(np.where(np.isfinite(jp), jp, np.nan))),
            "j_unstable_fraction": float(np.mean(~np.isfinite(jp)))}


def export_onnx(net, input_shape: tuple[int, int], path: str | Path) -> None:
    """ONNX with input ``cycle (N, 2, L)`` float32 and output ``probabilities (N, K)``."""
    torch = _torch()

    class WithSoftmax(torch.nn.Module):
        def __init__(self, inner) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, cycle):
            return torch.softmax(self.inner(cycle), dim=1)

    model = WithSoftmax(net).eval()
    dummy = torch.zeros((1, *input_shape), dtype=torch.float32)
    torch.onnx.export(model, (dummy,), str(path), dynamo=False, input_names=["cycle"],
                      output_names=["probabilities"], opset_version=17,
                      dynamic_axes={"cycle": {0: "batch"}, "probabilities": {0: "batch"}})
