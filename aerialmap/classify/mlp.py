"""A small torch MLP for cell classification, trained class-balanced.

torch is imported only where a network is trained or built: applying a saved one-hidden-layer model (the
presets) runs in compiled numpy kernels (:mod:`aerialmap.classify.context`), so classifying a tile does not
load torch at all.

Presets:

* ``paper``: one hidden layer of 3 sigmoid units, plain SGD (backprop) with learning rate 0.05, training
  examples alternating between classes (each step sees one example of each class in turn);
* ``large``: one hidden layer of 8 tanh units (3 for the context networks), Adam, minibatches that only
  partly even out the classes (``class_balance`` 0.2), for training sets of :data:`LARGE_TRAINING_CELLS` cells or more;
* ``default``: ``paper`` below :data:`LARGE_TRAINING_CELLS` training cells, ``large`` from there on (both
  measured best in their range, see docs/accuracy.md: the paper's network on a tile's 10 % split, the
  wider one when whole tiles are the training data and the model is applied to tiles it never saw);
* ``wide``: two hidden layers of 32 tanh units, Adam, class-balanced minibatches, weight decay (applied
  through torch, slower than the one-layer presets).
"""

from __future__ import annotations

import contextlib
import logging
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import Field

from ..config import StrictModel
from ..errors import LabelError

if TYPE_CHECKING:
    from torch import nn

log = logging.getLogger(__name__)


class MLPConfig(StrictModel):
    """Network and training settings (see :data:`PRESETS`).

    Attributes
    ----------
    hidden : list of int
        Units of each hidden layer.
    activation : {"tanh", "sigmoid", "relu"}
        Activation of the hidden layers.
    optimizer : {"sgd", "adam"}
        Optimiser of the training.
    lr : float
        Initial learning rate (cosine decay to 5 % of it).
    weight_decay : float
        L2 weight decay.
    steps : int
        Optimisation steps.
    batch_per_class : int
        Examples of each class drawn per step (class-balanced training).
    seed : int
        Seed of the initial weights and the draws.
    class_balance : float
        How much the draws even out the classes: 1 draws every class equally often (``batch_per_class`` of
        each per step, in turn), 0 draws cells as they come (class frequencies of the training data), and in
        between a class of ``n`` cells is drawn in proportion to ``n ** (1 - class_balance)``. Full balance
        makes a rare class win every ambiguous cell (high recall, low precision).
    share_first_layer : bool
        The context networks keep the first network's weights and biases of the features (only their
        context weights and output layer are trained), so applying a model needs one first-layer projection
        per cell instead of one per network: a third of the memory and the work for two context
        iterations (one-hidden-layer networks).
    context_hidden : list of int, optional
        Hidden layers of the context networks (default: ``hidden``); narrower ones keep fewer numbers per
        cell while a map is classified.
    """

    hidden: tuple[int, ...] = (32, 32)
    activation: Literal["tanh", "sigmoid", "relu"] = "tanh"
    optimizer: Literal["sgd", "adam"] = "adam"
    lr: float = Field(default=0.01, gt=0)
    weight_decay: float = Field(default=1e-4, ge=0)
    steps: int = Field(default=1500, ge=1)
    batch_per_class: int = Field(default=64, ge=1)
    seed: int = 0
    class_balance: float = Field(default=1.0, ge=0, le=1)
    share_first_layer: bool = False
    context_hidden: tuple[int, ...] | None = None

    def for_network(self, index: int) -> MLPConfig:
        """The settings of the chain's network ``index`` (the context networks may be narrower)."""
        if index > 0 and self.context_hidden is not None:
            return self.model_copy(update={"hidden": self.context_hidden, "context_hidden": None})
        return self


_PAPER = MLPConfig(hidden=(3,), activation="sigmoid", optimizer="sgd", lr=0.05, weight_decay=0.0, steps=6000,
                   batch_per_class=1)

_LARGE = MLPConfig(hidden=(8,), context_hidden=(3,), steps=3000, class_balance=0.2)

#: Training cells from which the ``default`` preset is the ``large`` network (below: the paper's)
LARGE_TRAINING_CELLS = 50_000

PRESETS: dict[str, MLPConfig] = {
    "paper": _PAPER,
    # measured on the LiDAR HD sample tiles (docs/accuracy.md): with ~10 % of a tile labelled (2.5 k cells)
    # the paper's tiny network generalises better than wider ones; trained on five whole tiles (125 k cells)
    # and applied to the sixth, the 8-unit tanh network with partial class balance is better on every class
    "default": _PAPER,
    "large": _LARGE,
    "wide": MLPConfig(),
}


def preset(name: str, n_train: int | None = None) -> MLPConfig:
    """The settings of a preset; ``default`` depends on ``n_train``, the number of training cells (``None``:
    the small-data network)."""
    from ..errors import ConfigError

    if name not in PRESETS:
        raise ConfigError(f"unknown model preset '{name}'; known: {', '.join(PRESETS)}")
    if name == "default" and n_train is not None and n_train >= LARGE_TRAINING_CELLS:
        return PRESETS["large"]
    return PRESETS[name]


def _activation(name: str):
    from torch import nn  # noqa: F811

    return {"tanh": nn.Tanh, "sigmoid": nn.Sigmoid, "relu": nn.ReLU}[name]()


@contextlib.contextmanager
def torch_threads(n: int = 1):
    """Run a block with ``n`` torch intra-op threads, restoring the previous setting afterwards.

    The networks are tiny: one thread is fastest, and avoids contention with parallel tile workers.
    """
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def build_network(n_in: int, n_out: int, config: MLPConfig) -> nn.Sequential:
    from torch import nn  # noqa: F811

    layers: list[nn.Module] = []
    prev = n_in
    for h in config.hidden:
        layers += [nn.Linear(prev, h), _activation(config.activation)]
        prev = h
    layers.append(nn.Linear(prev, n_out))
    return nn.Sequential(*layers)


def train_network(X: np.ndarray, y: np.ndarray, n_classes: int, config: MLPConfig, *,
                  class_names: list[str] | None = None,
                  fixed_first: tuple[np.ndarray, np.ndarray] | None = None) -> nn.Sequential:
    """Train an MLP on features ``X`` (n, d, scaled to [-1, 1]) and labels ``y`` (0..n_classes-1).

    Every optimisation step draws ``batch_per_class`` examples of each class (with replacement), so rare
    classes weigh as much as common ones, as in the paper's alternating presentation. Deterministic for a
    given seed. ``fixed_first``: ``(w (hidden, m), b (hidden,))``, the first layer's weights of the first ``m``
    inputs and its biases, kept fixed (only the other weights are trained).
    """
    import torch
    from torch import nn  # noqa: F811

    X = np.ascontiguousarray(X, dtype=np.float32)
    y = np.asarray(y, dtype=np.int64)
    present = np.unique(y)
    names = class_names or [str(i) for i in range(n_classes)]
    missing = [names[k] for k in range(n_classes) if k not in set(present.tolist())]
    if missing:
        raise LabelError(f"no training cells for class(es) {', '.join(missing)}: label some cells of each class "
                         f"or remove the class from the class list")
    gen = torch.Generator().manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net = build_network(X.shape[1], n_classes, config)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.Linear):
                bound = 1.0 / np.sqrt(m.in_features)
                m.weight.copy_(torch.empty_like(m.weight).uniform_(-bound, bound, generator=gen))
                m.bias.copy_(torch.empty_like(m.bias).uniform_(-bound, bound, generator=gen))
    keep = None
    if fixed_first is not None:
        fw = torch.as_tensor(np.asarray(fixed_first[0], dtype=np.float32))
        fb = torch.as_tensor(np.asarray(fixed_first[1], dtype=np.float32))
        if fw.shape[0] != net[0].out_features or fw.shape[1] > X.shape[1] or fb.shape != (net[0].out_features,):
            raise ValueError(f"fixed first layer {tuple(fw.shape)} does not fit a network of {X.shape[1]} inputs "
                             f"and {net[0].out_features} first units")
        keep = (fw, fb)

        def restore():
            with torch.no_grad():
                net[0].weight[:, :fw.shape[1]] = fw
                net[0].bias.copy_(fb)
        restore()
    if config.optimizer == "sgd":
        opt = torch.optim.SGD(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    else:
        opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.steps, eta_min=config.lr * 0.05)
    by_class = [np.nonzero(y == k)[0] for k in range(n_classes)]
    Xt = torch.from_numpy(X)
    yt = torch.from_numpy(y)
    loss_fn = nn.CrossEntropyLoss()
    net.train()
    b = config.batch_per_class
    # all draws up front: (steps, classes * b) indices, one example of each class in turn when b == 1
    if config.class_balance >= 1.0:
        draws = np.stack([idx[rng.integers(0, idx.size, (config.steps, b))] for idx in by_class], axis=1)
        draws = draws.reshape(config.steps, n_classes * b)
        if b > 1:
            draws = rng.permuted(draws, axis=1)
    else:
        draws = _partial_draws(by_class, config.steps, n_classes * b, 1.0 - config.class_balance, rng)
    draws_t = torch.from_numpy(draws)
    with torch_threads(1):
        for step in range(config.steps):
            sel = draws_t[step]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(net(Xt[sel]), yt[sel])
            loss.backward()
            opt.step()
            sched.step()
            if keep is not None:
                restore()
    net.eval()
    return net


def _partial_draws(by_class: list[np.ndarray], steps: int, size: int, power: float,
                   rng: np.random.Generator) -> np.ndarray:
    """``(steps, size)`` example indices, each class drawn with probability proportional to ``n_k ** power``."""
    n = np.array([idx.size for idx in by_class], dtype=np.float64)
    p = n ** power
    p /= p.sum()
    cls = rng.choice(len(by_class), size=(steps, size), p=p)
    pool = np.concatenate(by_class)
    offset = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
    within = (rng.random((steps, size)) * n[cls]).astype(np.int64)
    return pool[offset[cls] + np.minimum(within, n[cls].astype(np.int64) - 1)]


def predict_proba(net: nn.Sequential, X: np.ndarray, *, batch: int = 262144) -> np.ndarray:
    """Softmax class probabilities (n, k) as float32."""
    import torch

    out = []
    with torch.inference_mode(), torch_threads(1):
        for s in range(0, X.shape[0], batch):
            xb = torch.from_numpy(np.ascontiguousarray(X[s:s + batch], dtype=np.float32))
            out.append(torch.softmax(net(xb), dim=1).numpy())
    if not out:
        return np.zeros((0, net[-1].out_features), dtype=np.float32)
    return np.concatenate(out).astype(np.float32, copy=False)


def network_state(net: nn.Sequential) -> dict[str, np.ndarray]:
    """The network's parameters as numpy arrays (``"0.weight"``, ``"0.bias"``, ...; torch's names)."""
    return {k: v.detach().cpu().numpy().copy() for k, v in net.state_dict().items()}


def network_from_state(state: dict, n_in: int, n_out: int, config: MLPConfig) -> nn.Sequential:
    """A torch network from :func:`network_state` (numpy arrays or tensors)."""
    import torch

    net = build_network(n_in, n_out, config)
    net.load_state_dict({k: torch.as_tensor(np.asarray(v)) for k, v in state.items()})
    net.eval()
    return net
