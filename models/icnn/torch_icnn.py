"""Torch FICNN (paper eq. 2) and PICNN (paper eq. 3 / eq. 6) in the "amos" and "mpc" variants.

The equations are those of ``models.icnn.network``: hidden ReLU layers (the paper's "layers 4":
4 hidden layers of the given width, then the output layer of width 1; the PICNN's context path
has 4 layers of the same widths), output ``dT = output_scale_k * max(a_L, 0) - beta_k`` in K,
inputs scaled ``(x - input_mean) / input_std``, PICNN gates ``gz = relu`` and ``gy = relu``
("mpc") or identity ("amos"), ``Wz >= 0`` always and ``Wy >= 0`` for "mpc". ``to_numpy``
returns that ``network.ICNN``; ``from_numpy`` is the inverse. The leak forms live in
``models.icnn.torch_leak``; ``models.icnn.torch_factory`` picks the class of a form.

Every module is an *ensemble* of E independent members (a leading member axis on every weight,
batched matrix products); a single model is an ensemble of one. Members share nothing: the
summed loss gives each member exactly the gradient of its own loss, and Adam acts
element-wise. Non-negative weights are kept by projection, clamped at 0 after every optimiser
step (``project_``). Computation is in float64, so torch and numpy predictions agree to
rounding. ``docs/decisions.md`` says why.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from models.icnn import features as ft
from models.icnn.leak import DEFAULT_SLOPE_CAP, Leak
from models.icnn.network import (
    BOUNDED_GATE_VARIANTS,
    ICNN,
    LEAK_VARIANTS,
    Arch,
    FicnnLayers,
    PicnnLayers,
    Variant,
)
from models.icnn.schema import LEVELS, PAPER, FeatureSchema, levels_mass

DTYPE = torch.float64
ARCHS: tuple[Arch, ...] = ("ficnn", "picnn")
VARIANTS: tuple[Variant, ...] = ("mpc", "amos", "leak", "stable", "mass")

#: Paper Table 1 per sampling time: (hidden widths, beta in K, epochs)
TABLE_1: dict[int, tuple[tuple[int, ...], float, int]] = {
    20: ((9, 9, 9, 9), 0.8, 20),
    180: ((8, 8, 8, 8), 12.0, 40),
}

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Architecture:
    """What is trained: network family, variant, sampling time, widths, beta and epochs.

    hidden : widths of the hidden layers (the output layer of width 1 comes after them)
    beta_k : offset of the shifted-ReLU output, K (the prediction is >= -beta_k)
    epochs : passes over the training samples
    slope_cap : the stable variants' cap on f's temperature slope, share of the leak a + b
    """

    arch: Arch
    variant: Variant
    step_minutes: int
    hidden: tuple[int, ...]
    beta_k: float
    epochs: int
    slope_cap: float = DEFAULT_SLOPE_CAP

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}, got {self.arch!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.variant in LEAK_VARIANTS and self.arch != "picnn":
            raise ValueError(f"variant {self.variant!r} is a PICNN form, not {self.arch!r}")
        ft.periods_of(self.step_minutes)
        if not self.hidden or any(int(n) < 1 for n in self.hidden):
            raise ValueError(f"hidden widths must be positive integers, got {self.hidden}")
        if not (math.isfinite(self.beta_k) and self.beta_k >= 0.0):
            raise ValueError(f"beta_k must be finite and >= 0, got {self.beta_k}")
        if int(self.epochs) < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if not 0.0 <= self.slope_cap < 1.0:
            raise ValueError(f"slope_cap must be in [0, 1), got {self.slope_cap}")

    @property
    def name(self) -> str:
        """``"<arch>-<variant>"``, e.g. ``"picnn-mpc"``."""
        return f"{self.arch}-{self.variant}"

    @property
    def schema(self) -> FeatureSchema:
        """The feature set: eq. 9 for the paper's variants, lagged levels for the leak forms."""
        if self.variant == "mass":
            return levels_mass(self.step_minutes)
        return LEVELS if self.variant in LEAK_VARIANTS else PAPER

    @classmethod
    def paper(
        cls,
        arch: Arch,
        variant: Variant,
        step_minutes: int,
        *,
        hidden: Sequence[int] | None = None,
        beta_k: float | None = None,
        epochs: int | None = None,
    ) -> Architecture:
        """Table 1 defaults for a 20- or 180-minute model; any of them may be overridden.

        Another sampling time needs all three of ``hidden``, ``beta_k`` and ``epochs``.
        """
        default = TABLE_1.get(int(step_minutes))
        if default is None and (hidden is None or beta_k is None or epochs is None):
            raise ValueError(
                f"Table 1 gives defaults for 20 and 180 minutes, not {step_minutes}; "
                "pass hidden, beta_k and epochs"
            )
        d_hidden, d_beta, d_epochs = default if default is not None else ((), 0.0, 1)
        return cls(
            arch=arch,
            variant=variant,
            step_minutes=int(step_minutes),
            hidden=tuple(int(n) for n in (d_hidden if hidden is None else hidden)),
            beta_k=float(d_beta if beta_k is None else beta_k),
            epochs=int(d_epochs if epochs is None else epochs),
        )


def _as_member_array(value: Array | float, members: int, width: int | None, name: str) -> Array:
    """Broadcast per-feature (width,) or per-member (E, width) values to (E, width) or (E,)."""
    a = np.asarray(value, dtype=np.float64)
    shape = (members,) if width is None else (members, width)
    try:
        return np.broadcast_to(a, shape).copy()
    except ValueError as exc:
        raise ValueError(f"{name}: expected shape {shape[1:]} or {shape}, got {a.shape}") from exc


class IcnnEnsemble(nn.Module):
    """Common part of the torch FICNN and PICNN: scaling, output, projection, conversion.

    Weights are stored fused, one matrix per layer and path (see the subclasses); ``to_numpy``
    slices them apart.

    architecture : what to build (``architecture.arch`` must match the subclass)
    members : ensemble size E
    input_mean, input_std : shape (11,) or (E, 11), feature units; ``input_std > 0``
    output_scale_k : scalar or shape (E,), K, positive (the training target's std)
    seed : seed of the weight initialisation
    """

    arch: Arch
    main_w: nn.ParameterList

    def __init__(
        self,
        architecture: Architecture,
        *,
        members: int = 1,
        input_mean: Array | None = None,
        input_std: Array | None = None,
        output_scale_k: Array | float = 0.1,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if architecture.arch != self.arch:
            raise ValueError(f"{type(self).__name__} needs arch {self.arch!r}")
        if int(members) < 1:
            raise ValueError(f"members must be >= 1, got {members}")
        self.architecture = architecture
        self.members = int(members)
        self.schema = architecture.schema
        n = self.schema.n_features
        mean = _as_member_array(
            np.zeros(n) if input_mean is None else input_mean, self.members, n, "input_mean"
        )
        std = _as_member_array(
            np.ones(n) if input_std is None else input_std, self.members, n, "input_std"
        )
        scale = _as_member_array(output_scale_k, self.members, None, "output_scale_k")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
            raise ValueError("input_mean must be finite and input_std finite and positive")
        if not (np.all(np.isfinite(scale)) and np.all(scale > 0)):
            raise ValueError(f"output_scale_k must be finite and positive, got {scale}")
        self.convex_index: tuple[int, ...] = (
            tuple(range(n)) if self.arch == "ficnn" else self.schema.convex_index
        )
        self.context_index: tuple[int, ...] = (
            () if self.arch == "ficnn" else self.schema.context_index
        )
        self.input_mean: Tensor
        self.input_std: Tensor
        self.output_scale_k: Tensor
        self.register_buffer("input_mean", torch.tensor(mean, dtype=DTYPE))
        self.register_buffer("input_std", torch.tensor(std, dtype=DTYPE))
        self.register_buffer("output_scale_k", torch.tensor(scale, dtype=DTYPE))
        self._order = torch.tensor(self.convex_index + self.context_index, dtype=torch.long)
        self._generator = torch.Generator().manual_seed(int(seed))
        self._build()
        with torch.no_grad():
            self.output_bias().copy_((architecture.beta_k / self.output_scale_k)[:, None])

    # -- construction helpers ------------------------------------------------------------------
    @property
    def n_convex(self) -> int:
        return len(self.convex_index)

    @property
    def widths(self) -> tuple[int, ...]:
        """Layer widths n_1 .. n_L, 1 (hidden layers, then the output layer)."""
        return (*self.architecture.hidden, 1)

    @property
    def z_widths(self) -> tuple[int, ...]:
        """Width n_i of z_i entering layer i = 0 .. L (n_0 = 0)."""
        return (0, *self.architecture.hidden)

    @property
    def mpc(self) -> bool:
        """True when Wy must be non-negative (every variant but "amos")."""
        return self.architecture.variant != "amos"

    @property
    def bounded_gates(self) -> bool:
        """True when the PICNN gates are sigmoids (the stable variants)."""
        return self.architecture.variant in BOUNDED_GATE_VARIANTS

    def _draw(
        self,
        shape: tuple[int, ...],
        std: float,
        *,
        non_negative_mean: float | None = None,
        mean: float = 0.0,
    ) -> Tensor:
        """(E, *shape) normal weights; with ``non_negative_mean`` |N| scaled to that mean."""
        w = torch.randn((self.members, *shape), generator=self._generator, dtype=DTYPE)
        if non_negative_mean is not None:
            return w.abs() * (non_negative_mean * math.sqrt(math.pi / 2.0))
        return w * std + mean

    def _main_block(self, i: int) -> Tensor:
        """[Wz_i | Wy_i] stored transposed, (E, n_i + n_y, n_{i+1}): z-weights >= 0 (mean
        1/n_i, so the z path neither grows nor shrinks with depth), y-weights >= 0 for "mpc"."""
        n_out, n_in, n_y = self.widths[i], self.z_widths[i], self.n_convex
        gain = 0.3 if i == len(self.widths) - 1 else 1.0
        wz = self._draw((n_out, n_in), 0.0, non_negative_mean=1.0 / max(n_in, 1))
        std_y = 1.0 / math.sqrt(n_y)
        wy = (
            self._draw((n_out, n_y), 0.0, non_negative_mean=std_y * math.sqrt(2.0 / math.pi))
            if self.mpc
            else self._draw((n_out, n_y), std_y)
        )
        return (torch.cat([wz, wy], dim=-1) * gain).mT.contiguous()

    def _build(self) -> None:
        """Create the parameters (subclasses)."""
        raise NotImplementedError

    def output_bias(self) -> Tensor:
        """The bias of the output layer's argument a_L, shape (E, 1) (a parameter)."""
        raise NotImplementedError

    def main_weights(self) -> nn.ParameterList:
        """Fused, transposed [Wz_i | Wy_i] of each layer i = 0 .. L: (E, n_i + n_y, n_{i+1})."""
        return self.main_w

    def constrained(self) -> list[Tensor]:
        """Views of the weights required non-negative: every Wz, and every Wy for "mpc"."""
        if self.mpc:
            return list(self.main_weights())
        return [w[:, : self.z_widths[i], :] for i, w in enumerate(self.main_weights())]

    @torch.no_grad()
    def project_(self) -> None:
        """Clamp the constrained weights at 0 (call after every optimiser step)."""
        for w in self.constrained():
            w.clamp_(min=0.0)

    @torch.no_grad()
    def constraint_violation(self) -> float:
        """Largest negative entry among the constrained weights, as a positive number."""
        worst = [float(-w.min()) for w in self.constrained() if w.numel()]
        return max([0.0, *worst])

    # -- evaluation -----------------------------------------------------------------------------
    def _scaled(self, features: Tensor) -> Tensor:
        """Scaled inputs (E, B, F), reordered: convex inputs y first, then the context."""
        n = self.schema.n_features
        x = features if features.dim() == 3 else features.expand(self.members, -1, -1)
        if x.dim() != 3 or x.shape[0] != self.members or x.shape[2] != n:
            raise ValueError(
                f"expected features of shape (B, {n}) or "
                f"({self.members}, B, {n}), got {tuple(features.shape)}"
            )
        xs = (x - self.input_mean[:, None, :]) / self.input_std[:, None, :]
        return torch.index_select(xs, 2, self._order)

    def output_preactivation(self, features: Tensor) -> Tensor:
        """a_L, the argument of the output's shifted ReLU, shape (E, B)."""
        raise NotImplementedError

    def forward(self, features: Tensor) -> Tensor:
        """dT in K, shape (E, B), for raw features (B, 11) (shared) or (E, B, 11)."""
        a = self.output_preactivation(features)
        return self.output_scale_k[:, None] * torch.relu(a) - self.architecture.beta_k

    @torch.no_grad()
    def calibrate_output_(self, features: Tensor, target_k: Tensor) -> None:
        """Shift the output bias so that each member's mean a_L on ``features`` is
        ``(beta_k + mean target) / output_scale_k``: the mean prediction starts at the mean
        target, in the active region of the shifted ReLU, so training does not start dead.

        features : (B, 11) or (E, B, 11); target_k : (B,) or (E, B), K
        """
        a = self.output_preactivation(features)
        t = target_k if target_k.dim() == 2 else target_k.expand(self.members, -1)
        wanted = (t.mean(dim=1) + self.architecture.beta_k) / self.output_scale_k
        self.output_bias().add_((wanted - a.mean(dim=1))[:, None])

    # -- conversion -----------------------------------------------------------------------------
    def _layers(self, member: int) -> FicnnLayers | PicnnLayers:
        raise NotImplementedError

    def to_numpy(self, member: int = 0) -> ICNN:
        """Member ``member`` as a numpy ``network.ICNN`` (same scaling, output and weights)."""
        if not 0 <= member < self.members:
            raise IndexError(f"member must be in [0, {self.members}), got {member}")
        return ICNN(
            arch=self.arch,
            variant=self.architecture.variant,
            step_minutes=self.architecture.step_minutes,
            convex_index=self.convex_index,
            context_index=self.context_index,
            input_mean=_numpy(self.input_mean[member]),
            input_std=_numpy(self.input_std[member]),
            output_scale_k=float(self.output_scale_k[member]),
            beta_k=float(self.architecture.beta_k),
            layers=self._layers(member),
            schema=self.schema,
            leak=self._leak(member),
        )

    def _leak(self, member: int) -> Leak | None:
        """The leak terms of one member (the leak forms only)."""
        return None

    def _split_main(self, member: int) -> tuple[tuple[Array, ...], tuple[Array, ...]]:
        """(wz, wy) per layer for one member, numpy."""
        wz, wy = [], []
        for i, w in enumerate(self.main_weights()):
            m = _numpy(w[member]).T
            wz.append(m[:, : self.z_widths[i]].copy())
            wy.append(m[:, self.z_widths[i] :].copy())
        return tuple(wz), tuple(wy)

    @classmethod
    def _empty_like(cls, icnns: Sequence[ICNN]) -> IcnnEnsemble:
        first = _check_same(icnns, cls.arch)
        return cls(
            _architecture_of(first),
            members=len(icnns),
            input_mean=np.stack([m.input_mean for m in icnns]),
            input_std=np.stack([m.input_std for m in icnns]),
            output_scale_k=np.array([m.output_scale_k for m in icnns]),
        )

    @torch.no_grad()
    def _load_main(self, layers: Sequence[FicnnLayers | PicnnLayers]) -> None:
        for i, w in enumerate(self.main_weights()):
            stacked = np.stack([np.concatenate([p.wz[i], p.wy[i]], axis=1).T for p in layers])
            w.copy_(torch.tensor(stacked, dtype=DTYPE))


def _numpy(t: Tensor) -> Array:
    return np.array(t.detach().numpy(), dtype=np.float64, copy=True)


class FICNN(IcnnEnsemble):
    """Fully input convex network (paper eq. 2): ``z_{i+1} = relu(Wz_i z_i + Wy_i y + b_i)``.

    Storage (transposed, so that a layer is one ``baddbmm``): ``main_w[i]`` = [Wz_i | Wy_i]^T
    of shape (E, n_i + 11, n_{i+1}), ``main_b[i]`` = b_i of shape (E, 1, n_{i+1}).
    """

    arch: Arch = "ficnn"

    def _build(self) -> None:
        self.main_w = nn.ParameterList(
            nn.Parameter(self._main_block(i)) for i in range(len(self.widths))
        )
        self.main_b = nn.ParameterList(nn.Parameter(self._draw((1, n), 0.1)) for n in self.widths)

    def output_bias(self) -> Tensor:
        bias: Tensor = self.main_b[-1]
        return bias[:, 0, :]

    def output_preactivation(self, features: Tensor) -> Tensor:
        y = self._scaled(features)
        pre = y
        for i, (w, b) in enumerate(zip(self.main_w, self.main_b, strict=True)):
            inp = y if i == 0 else torch.cat([torch.relu(pre), y], dim=2)
            pre = torch.baddbmm(b, inp, w)
        return pre[..., 0]

    def _layers(self, member: int) -> FicnnLayers:
        wz, wy = self._split_main(member)
        b = tuple(_numpy(p[member][0]) for p in self.main_b)
        return FicnnLayers(wz=wz, wy=wy, b=b)

    @classmethod
    def from_numpy(cls, icnns: Sequence[ICNN]) -> FICNN:
        """An ensemble whose member e is ``icnns[e]`` (all "ficnn", one architecture)."""
        module = cls._empty_like(icnns)
        if not isinstance(module, FICNN):  # pragma: no cover
            raise TypeError("expected an FICNN")
        layers = [_layers_of(m, FicnnLayers) for m in icnns]
        module._load_main(layers)
        with torch.no_grad():
            for i, b in enumerate(module.main_b):
                b.copy_(torch.tensor(np.stack([p.b[i][None, :] for p in layers]), dtype=DTYPE))
        return module


class PICNN(IcnnEnsemble):
    """Partially input convex network (paper eq. 3 with the gates of eq. 6).

    Context path ``v_{i+1} = relu(Wt_i v_i + bt_i)`` from the 6 context features; layer i:
    ``z_{i+1} = relu(Wz_i (z_i * gz) + Wy_i (y * gy) + Wv_i v_i + b_i)`` with
    ``gz = relu(Wzv_i v_i + bz_i)`` and ``gy = relu(Wyv_i v_i + by_i)`` ("mpc") or
    ``gy = Wyv_i v_i + by_i`` ("amos"). The gate biases start at 1, so the gates start open.

    Storage (transposed, one ``baddbmm`` per product): everything linear in v_i is one matrix
    ``ctx_w[i]`` = [Wzv_i; Wyv_i; Wt_i; Wv_i]^T of shape (E, nv_i, R_i) (Wt only for i < L)
    with bias ``ctx_b[i]`` = [bz_i; by_i; bt_i; b_i] of shape (E, 1, R_i); ``main_w[i]`` =
    [Wz_i | Wy_i]^T of shape (E, n_i + 5, n_{i+1}).
    """

    arch: Arch = "picnn"

    @property
    def v_widths(self) -> tuple[int, ...]:
        """Context widths nv_0 .. nv_L (nv_0 = 6 context features, then the hidden widths)."""
        return (len(self.context_index), *self.architecture.hidden)

    def _rows(self, i: int) -> tuple[int, int, int, int]:
        """Sizes of the parts of ctx_w[i]'s output: (gz, gy, v_next, c)."""
        v_next = self.v_widths[i + 1] if i < len(self.architecture.hidden) else 0
        return self.z_widths[i], self.n_convex, v_next, self.widths[i]

    def _build(self) -> None:
        main, ctx_w, ctx_b = [], [], []
        for i in range(len(self.widths)):
            nv = self.v_widths[i]
            n_gz, n_gy, n_v, n_c = self._rows(i)
            w = [
                self._draw((n_gz, nv), 0.1 / math.sqrt(nv)),
                self._draw((n_gy, nv), 0.1 / math.sqrt(nv)),
                self._draw((n_v, nv), math.sqrt(2.0 / nv)),
                self._draw((n_c, nv), 0.5 / math.sqrt(nv)),
            ]
            b = [
                self._draw((n_gz,), 0.1, mean=1.0),
                self._draw((n_gy,), 0.1, mean=1.0),
                self._draw((n_v,), 0.1),
                self._draw((n_c,), 0.1),
            ]
            ctx_w.append(torch.cat(w, dim=1).mT.contiguous())
            ctx_b.append(torch.cat(b, dim=1)[:, None, :].contiguous())
            main.append(self._main_block(i))
        self.main_w = nn.ParameterList(nn.Parameter(w) for w in main)
        self.ctx_w = nn.ParameterList(nn.Parameter(w) for w in ctx_w)
        self.ctx_b = nn.ParameterList(nn.Parameter(b) for b in ctx_b)
        self._plan = tuple(self._rows(i) for i in range(len(self.widths)))

    def output_bias(self) -> Tensor:
        bias: Tensor = self.ctx_b[-1]
        return bias[:, 0, -1:]

    def output_preactivation(self, features: Tensor) -> Tensor:
        xs = self._scaled(features)
        y, v = torch.split(xs, [self.n_convex, len(self.context_index)], dim=2)
        mpc, bounded = self.mpc, self.bounded_gates
        pre = y
        layers = zip(self.ctx_w, self.ctx_b, self.main_w, self._plan, strict=True)
        for i, (cw, cb, mw, (n_gz, n_gy, n_v, n_c)) in enumerate(layers):
            out = torch.baddbmm(cb, v, cw)
            if bounded:
                act, v_pre, c = torch.split(out, [n_gz + n_gy, n_v, n_c], dim=2)
                gates, v_next = torch.sigmoid(act), torch.relu(v_pre)
            elif mpc:
                act, c = torch.split(out, [n_gz + n_gy + n_v, n_c], dim=2)
                gates, v_next = torch.split(torch.relu(act), [n_gz + n_gy, n_v], dim=2)
            else:
                gz, gy, v_pre, c = torch.split(out, [n_gz, n_gy, n_v, n_c], dim=2)
                gates = torch.cat([torch.relu(gz), gy], dim=2) if i else gy
                v_next = torch.relu(v_pre)
            inp = y if i == 0 else torch.cat([torch.relu(pre), y], dim=2)
            pre = torch.baddbmm(c, inp * gates, mw)
            v = v_next
        return pre[..., 0]

    def _layers(self, member: int) -> PicnnLayers:
        wz, wy = self._split_main(member)
        cols: dict[str, list[Array]] = {
            k: [] for k in ("wt", "bt", "wzv", "bz", "wyv", "by", "wv", "b")
        }
        for i in range(len(self.widths)):
            n_gz, n_gy, n_v, _ = self._rows(i)
            cuts = np.cumsum([n_gz, n_gy, n_v])
            w = np.split(_numpy(self.ctx_w[i][member]).T, cuts, axis=0)
            b = np.split(_numpy(self.ctx_b[i][member][0]), cuts)
            for key, k in (("wzv", 0), ("wyv", 1), ("wv", 3)):
                cols[key].append(w[k].copy())
            for key, k in (("bz", 0), ("by", 1), ("b", 3)):
                cols[key].append(b[k].copy())
            if n_v:
                cols["wt"].append(w[2].copy())
                cols["bt"].append(b[2].copy())
        return PicnnLayers(wz=wz, wy=wy, **{k: tuple(v) for k, v in cols.items()})

    @classmethod
    def from_numpy(cls, icnns: Sequence[ICNN]) -> PICNN:
        """An ensemble whose member e is ``icnns[e]`` (all "picnn", one architecture)."""
        module = cls._empty_like(icnns)
        if not isinstance(module, PICNN):  # pragma: no cover
            raise TypeError("expected a PICNN")
        layers = [_layers_of(m, PicnnLayers) for m in icnns]
        module._load_main(layers)
        depth = len(module.architecture.hidden)
        with torch.no_grad():
            for i in range(len(module.widths)):
                ws, bs = [], []
                for p in layers:
                    wt = [p.wt[i]] if i < depth else []
                    bt = [p.bt[i]] if i < depth else []
                    ws.append(np.concatenate([p.wzv[i], p.wyv[i], *wt, p.wv[i]], axis=0))
                    bs.append(np.concatenate([p.bz[i], p.by[i], *bt, p.b[i]]))
                module.ctx_w[i].copy_(torch.tensor(np.stack([w.T for w in ws]), dtype=DTYPE))
                module.ctx_b[i].copy_(torch.tensor(np.stack(bs)[:, None, :], dtype=DTYPE))
        return module


_L = TypeVar("_L", FicnnLayers, PicnnLayers)


def _layers_of(model: ICNN, kind: type[_L]) -> _L:
    if not isinstance(model.layers, kind):
        raise ValueError(f"expected {kind.__name__}, got {type(model.layers).__name__}")
    return model.layers


def _architecture_of(model: ICNN, epochs: int = 1) -> Architecture:
    """The architecture of a numpy network (``epochs`` is not stored in it)."""
    hidden = tuple(int(b.shape[0]) for b in model.layers.b[:-1])
    cap = None if model.leak is None else model.leak.slope_cap
    return Architecture(
        arch=model.arch,
        variant=model.variant,
        step_minutes=model.step_minutes,
        hidden=hidden,
        beta_k=model.beta_k,
        epochs=epochs,
        slope_cap=DEFAULT_SLOPE_CAP if cap is None else cap,
    )


def _check_same(icnns: Sequence[ICNN], arch: Arch) -> ICNN:
    if not icnns:
        raise ValueError("from_numpy needs at least one network")
    ref = _architecture_of(icnns[0])
    expected_convex = (
        tuple(range(ft.N_FEATURES)) if arch == "ficnn" else ref.schema.convex_index
    )
    for k, m in enumerate(icnns):
        if m.arch != arch:
            raise ValueError(f"network {k}: expected arch {arch!r}, got {m.arch!r}")
        if m.convex_index != expected_convex:
            raise ValueError(
                f"network {k}: convex inputs {m.convex_index} differ from the feature "
                f"schema's {expected_convex}"
            )
        if _architecture_of(m) != ref:
            raise ValueError(f"network {k}: architecture differs from network 0")
    return icnns[0]

