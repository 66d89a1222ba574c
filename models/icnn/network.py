"""Input convex networks evaluated with numpy: parameters, forward pass and their affine form.

Training is in torch (``torch_icnn``); everything downstream evaluates the numpy parameters here,
so a controller never imports torch. In the paper's notation a network has ``L`` hidden ReLU
layers and an output of width 1, ``dT = output_scale_k * max(a_L, 0) - beta_k`` in K, on inputs
scaled by ``(x - input_mean) / input_std`` (``input_std > 0`` keeps convexity and monotonicity).

FICNN (paper eq. 2):  ``z_{i+1} = relu(Wz_i z_i + Wy_i y + b_i)``.

PICNN (paper eq. 3 and 6), with context path ``v_0 = y~``, ``v_{i+1} = relu(Wt_i v_i + bt_i)``:

    z_{i+1} = relu( Wz_i (z_i * gz(Wzv_i v_i + bz_i)) + Wy_i (y * gy(Wyv_i v_i + by_i))
                    + Wv_i v_i + b_i )

Variants: "mpc" (Propositions 1 and 2: Wz, Wy >= 0, relu gates; convex and non-decreasing in y,
hence convex along rollouts); "amos" (Amos et al. 2017: Wz >= 0, gz = relu, gy = identity;
convex for one step only); "leak", "stable" and "mass" are PICNNs over a levels schema with a
linear leak added, ``dT = leak_row @ x + f(x)`` (``models.icnn.leak``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from models.errors import ArtifactError
from models.icnn.leak import Leak, temperature_columns, temperature_slope_bound
from models.icnn.schema import PAPER, FeatureSchema

Array = NDArray[np.float64]
Arch = Literal["ficnn", "picnn"]
Variant = Literal["mpc", "amos", "leak", "stable", "mass"]
#: the variants with a leak term, over a levels schema
LEAK_VARIANTS: tuple[Variant, ...] = ("leak", "stable", "mass")
#: the variants whose gates are sigmoids (bounded by 1), so that f's slope can be capped
BOUNDED_GATE_VARIANTS: tuple[Variant, ...] = ("stable", "mass")


def _sigmoid(x: Array) -> Array:
    out: Array = 0.5 * (1.0 + np.tanh(0.5 * x))  # no overflow warning for large |x|
    return out


@dataclass(frozen=True)
class FicnnLayers:
    """FICNN weights: ``wz[0]`` (n_1, 0), ``wz[i]`` (n_{i+1}, n_i), ``wy[i]`` (n_{i+1}, n_y)."""

    wz: tuple[Array, ...]
    wy: tuple[Array, ...]
    b: tuple[Array, ...]


@dataclass(frozen=True)
class PicnnLayers:
    """PICNN weights, one tuple entry per layer i = 0 .. L (the context path has L entries).

    Shapes: wt[i] (nv_{i+1}, nv_i), bt[i] (nv_{i+1},), wz[i] (n_{i+1}, n_i), wzv[i] (n_i, nv_i),
    bz[i] (n_i,), wy[i] (n_{i+1}, n_y), wyv[i] (n_y, nv_i), by[i] (n_y,), wv[i] (n_{i+1}, nv_i),
    b[i] (n_{i+1},); with n_0 = 0 and nv_0 = number of context inputs.
    """

    wt: tuple[Array, ...]
    bt: tuple[Array, ...]
    wz: tuple[Array, ...]
    wzv: tuple[Array, ...]
    bz: tuple[Array, ...]
    wy: tuple[Array, ...]
    wyv: tuple[Array, ...]
    by: tuple[Array, ...]
    wv: tuple[Array, ...]
    b: tuple[Array, ...]


def _relu(x: Array) -> Array:
    return np.maximum(x, 0.0)


@dataclass(frozen=True)
class AffineStack:
    """The network with its context fixed: a max-affine composition in the raw feature vector x.

    ``z_{i+1} = relu(a[i] @ z_i + b[i] @ x + c[i])`` for i = 0 .. L, ``dT = linear @ x +
    output_scale_k * z_{L+1} - beta_k``. ``a[0]`` has shape (n_1, 0); ``b[i]`` (n_{i+1},
    n_features) acts on the *unscaled* features (scaling folded in, zero columns for a PICNN's
    context). For the variants convex along rollouts every ``a[i]`` and ``b[i]`` is non-negative.
    ``linear`` (n_features,) is the leak row, or the whole of a linear model (no layers); None
    means zero.
    """

    a: tuple[Array, ...]
    b: tuple[Array, ...]
    c: tuple[Array, ...]
    output_scale_k: float
    beta_k: float
    linear: Array | None = None

    def _linear_part(self, x: Array) -> Array | float:
        return 0.0 if self.linear is None else x @ self.linear

    def predict(self, x: Array) -> Array:
        """dT in K for features ``x`` of shape (..., n_features); returns shape (...)."""
        if not self.a:
            out: Array = np.asarray(self._linear_part(x) - self.beta_k)
            return out
        z = np.zeros((*x.shape[:-1], 0))
        for a, b, c in zip(self.a, self.b, self.c, strict=True):
            z = _relu(z @ a.T + x @ b.T + c)
        return self._linear_part(x) + self.output_scale_k * z[..., 0] - self.beta_k

    def value_and_gradient(self, x: Array) -> tuple[float, Array]:
        """dT in K at one feature vector ``x`` (n_features,) and a (sub)gradient d dT / dx.

        At a kink of a ReLU the derivative of the active-side (positive argument) is used; any
        choice is a valid subgradient of the convex function.
        """
        lin = np.zeros(x.shape[0]) if self.linear is None else self.linear
        if not self.a:
            return float(lin @ x - self.beta_k), lin.copy()
        z = np.zeros(0)
        jac = np.zeros((0, x.shape[0]))
        for a, b, c in zip(self.a, self.b, self.c, strict=True):
            pre = a @ z + b @ x + c
            active = (pre > 0.0).astype(np.float64)
            jac = active[:, None] * (a @ jac + b)
            z = active * pre
        value = float(lin @ x + self.output_scale_k * z[0] - self.beta_k)
        return value, lin + self.output_scale_k * jac[0]


@dataclass(frozen=True)
class ICNN:
    """A trained input convex network with its feature scaling, for one sampling time.

    Parameters
    ----------
    arch, variant : network family and convexity variant (see module docstring)
    step_minutes : sampling time the network predicts over, minutes
    convex_index : positions in the feature vector of the convex inputs y (PICNN); an FICNN
        takes every feature as convex input and has ``convex_index == all``
    context_index : positions of the non-convex (context) inputs; empty for an FICNN
    input_mean, input_std : shape (n_features,), feature units; ``input_std > 0``
    output_scale_k, beta_k : the output is ``output_scale_k * max(a_L, 0) - beta_k`` in K
    layers : the weights
    schema : the feature set (``models.icnn.schema``); the paper's eq. 9 unless a leak form
    leak : the leak terms of the leak forms (None for the paper's variants)
    """

    arch: Arch
    variant: Variant
    step_minutes: int
    convex_index: tuple[int, ...]
    context_index: tuple[int, ...]
    input_mean: Array
    input_std: Array
    output_scale_k: float
    beta_k: float
    layers: FicnnLayers | PicnnLayers
    schema: FeatureSchema = PAPER
    leak: Leak | None = None

    def __post_init__(self) -> None:
        n = self.input_mean.shape[0]
        if self.input_std.shape != (n,) or np.any(~(self.input_std > 0)):
            raise ArtifactError(f"input_std must have shape ({n},) and be positive")
        if n != self.schema.n_features:
            raise ArtifactError(
                f"schema {self.schema.name!r} has {self.schema.n_features} features, "
                f"the scaling {n}"
            )
        if sorted(self.convex_index + self.context_index) != list(range(n)):
            raise ArtifactError("convex_index and context_index must partition the features")
        if not (self.output_scale_k > 0):
            raise ArtifactError(f"output_scale_k must be positive, got {self.output_scale_k}")
        if self.arch == "ficnn" and not isinstance(self.layers, FicnnLayers):
            raise ArtifactError("arch 'ficnn' needs FicnnLayers")
        if self.arch == "picnn" and not isinstance(self.layers, PicnnLayers):
            raise ArtifactError("arch 'picnn' needs PicnnLayers")
        if self.arch == "ficnn" and self.context_index:
            raise ArtifactError("an FICNN has no context inputs")
        self._check_form()
        violation = self.constraint_violation()
        if violation > 0.0:
            raise ArtifactError(
                f"{self.arch}-{self.variant} weights violate the convexity constraints by "
                f"{violation:.3g} (negative entries where non-negative ones are required)"
            )
        self._check_slope_cap()

    def _check_form(self) -> None:
        """The variant, the schema and the leak must belong together."""
        name = f"{self.arch}-{self.variant}"
        if self.variant in LEAK_VARIANTS:
            wanted = "levels-mass" if self.variant == "mass" else "levels"
            if self.arch != "picnn" or self.schema.name != wanted or self.leak is None:
                raise ArtifactError(
                    f"{name}: a leak form is a PICNN over the {wanted!r} schema with leak terms"
                )
            if (self.variant in BOUNDED_GATE_VARIANTS) != (self.leak.slope_cap is not None):
                raise ArtifactError(f"{name}: the stable variants, and only they, cap the slope")
            if self.convex_index != self.schema.convex_index:
                raise ArtifactError(
                    f"{name}: convex inputs differ from schema {self.schema.name!r}"
                )
            self.leak.linear_row(self.schema)  # checks the number of coefficients
        elif self.schema.name != "paper" or self.leak is not None:
            raise ArtifactError(f"{name}: the paper's variants read the 'paper' schema, no leak")

    def _check_slope_cap(self) -> None:
        if self.leak is None or self.leak.slope_cap is None:
            return
        bound = self.temperature_slope_bound()
        cap = self.leak.slope_cap * self.leak.restoring
        if bound > cap * (1.0 + 1e-9) + 1e-15:
            raise ArtifactError(
                f"{self.arch}-{self.variant}: f's temperature slope bound {bound:.6g} exceeds "
                f"slope_cap * (a + b) = {cap:.6g}; the free response would not be guaranteed "
                "to decay"
            )

    def temperature_slope_bound(self) -> float:
        """Bound on f's total slope in the room temperatures (``leak.temperature_slope_bound``);
        only meaningful for the stable variants (gates in (0, 1))."""
        return temperature_slope_bound(
            self.layers.wz,
            self.layers.wy,
            self.convex_index,
            self.input_std,
            self.schema,
            self.output_scale_k,
        )

    @property
    def n_features(self) -> int:
        return int(self.input_mean.shape[0])

    @property
    def name(self) -> str:
        """``"<arch>-<variant>"``, e.g. ``"picnn-mpc"``."""
        return f"{self.arch}-{self.variant}"

    @property
    def rollout_convex(self) -> bool:
        """True when predictions are convex and non-decreasing in y along multi-step rollouts."""
        return self.variant != "amos"

    @property
    def stable_by_construction(self) -> bool:
        """True when the free response decays from every state (the capped leak forms)."""
        return self.leak is not None and self.leak.slope_cap is not None

    def leak_row(self) -> Array | None:
        """The leak as a row over the features (``dT`` gets ``leak_row @ x``), or None."""
        return None if self.leak is None else self.leak.linear_row(self.schema)

    def constraint_violation(self) -> float:
        """Largest negative entry (as a positive number) among the weights required >= 0."""
        required = list(self.layers.wz)
        if self.variant != "amos":
            required += list(self.layers.wy)
        worst = [float(-w.min()) for w in required if w.size]
        return max([0.0, *worst])

    # -- evaluation -----------------------------------------------------------------------
    def predict(self, features: Array) -> Array:
        """dT in K over one step for ``features`` of shape (batch, n_features); returns (batch,)."""
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(
                f"expected features of shape (batch, {self.n_features}), got {x.shape}"
            )
        xs = (x - self.input_mean) / self.input_std
        y = xs[:, list(self.convex_index)]
        if isinstance(self.layers, FicnnLayers):
            z = np.zeros((x.shape[0], 0))
            for wz, wy, b in zip(self.layers.wz, self.layers.wy, self.layers.b, strict=True):
                z = _relu(z @ wz.T + y @ wy.T + b)
        else:
            z = self._picnn_forward(xs[:, list(self.context_index)], y)
        out: Array = self.output_scale_k * z[:, 0] - self.beta_k
        row = self.leak_row()
        return out if row is None else out + x @ row

    def _gates(self, v: Array, i: int) -> tuple[Array, Array]:
        """(gz, gy) of layer i for context activations v (batch, nv_i)."""
        p = self.layers
        assert isinstance(p, PicnnLayers)
        gz_pre = v @ p.wzv[i].T + p.bz[i]
        gy_pre = v @ p.wyv[i].T + p.by[i]
        if self.variant in BOUNDED_GATE_VARIANTS:
            return _sigmoid(gz_pre), _sigmoid(gy_pre)
        gy = gy_pre if self.variant == "amos" else _relu(gy_pre)
        return _relu(gz_pre), gy

    def _picnn_forward(self, v: Array, y: Array) -> Array:
        p = self.layers
        assert isinstance(p, PicnnLayers)
        z = np.zeros((y.shape[0], 0))
        for i in range(len(p.b)):
            gz, gy = self._gates(v, i)
            z = _relu((z * gz) @ p.wz[i].T + (y * gy) @ p.wy[i].T + v @ p.wv[i].T + p.b[i])
            if i < len(p.wt):
                v = _relu(v @ p.wt[i].T + p.bt[i])
        return z

    def affine_stack(self, context_features: Array) -> AffineStack:
        """The network with context fixed at one feature vector (n_features,), raw units.

        Only the context entries of ``context_features`` are used (none for an FICNN); the
        returned stack is valid for every value of the convex inputs.
        """
        x = np.asarray(context_features, dtype=np.float64)
        if x.shape != (self.n_features,):
            raise ValueError(
                f"expected context features of shape ({self.n_features},), got {x.shape}"
            )
        n = self.n_features
        inv_std = 1.0 / self.input_std
        # Embed y-weights into the full feature vector: y = S @ ((x - mean) * inv_std).
        select = np.zeros((len(self.convex_index), n))
        select[np.arange(len(self.convex_index)), list(self.convex_index)] = 1.0
        a_list: list[Array] = []
        b_list: list[Array] = []
        c_list: list[Array] = []

        def embed(wy_eff: Array, c: Array) -> None:
            b_full = (wy_eff @ select) * inv_std
            b_list.append(b_full)
            c_list.append(c - b_full @ self.input_mean)

        if isinstance(self.layers, FicnnLayers):
            for wz, wy, b in zip(self.layers.wz, self.layers.wy, self.layers.b, strict=True):
                a_list.append(wz)
                embed(wy, b)
        else:
            p = self.layers
            v = (((x - self.input_mean) * inv_std)[list(self.context_index)])[None, :]
            for i in range(len(p.b)):
                gz, gy = self._gates(v, i)
                a_list.append(p.wz[i] * gz[0][None, :])
                embed(p.wy[i] * gy[0][None, :], (v @ p.wv[i].T)[0] + p.b[i])
                if i < len(p.wt):
                    v = _relu(v @ p.wt[i].T + p.bt[i])
        return AffineStack(
            a=tuple(a_list),
            b=tuple(b_list),
            c=tuple(c_list),
            output_scale_k=self.output_scale_k,
            beta_k=self.beta_k,
            linear=self.leak_row(),
        )


def random_icnn(
    arch: Arch,
    variant: Variant,
    rng: np.random.Generator,
    *,
    step_minutes: int = 20,
    hidden: Sequence[int] = (9, 9, 9, 9),
    convex_index: Sequence[int],
    context_index: Sequence[int],
    input_mean: Array,
    input_std: Array,
    output_scale_k: float = 0.1,
    beta_k: float = 0.8,
    schema: FeatureSchema = PAPER,
    leak: Leak | None = None,
) -> ICNN:
    """A network with random weights that satisfy the variant's constraints (tests, benchmarks).

    Weights required non-negative are drawn from |N(0, s)|, the others from N(0, s), with s the
    inverse square root of the fan-in. For a stable variant the temperature columns of ``Wy``
    are scaled down onto the slope cap where the draw exceeds it.
    """

    def draw(shape: tuple[int, ...], non_negative: bool) -> Array:
        scale = 1.0 / np.sqrt(max(shape[-1], 1)) if len(shape) > 1 else 0.5
        w = rng.normal(0.0, scale, size=shape)
        return np.abs(w) if non_negative else w

    mpc = variant != "amos"
    widths = [*hidden, 1]
    if arch == "ficnn":
        n_y = len(input_mean)
        wz, wy, b = [], [], []
        prev = 0
        for n in widths:
            wz.append(draw((n, prev), True))
            wy.append(draw((n, n_y), mpc))
            b.append(draw((n,), False))
            prev = n
        layers: FicnnLayers | PicnnLayers = FicnnLayers(tuple(wz), tuple(wy), tuple(b))
        convex_index, context_index = tuple(range(n_y)), ()
    else:
        n_y, nv = len(convex_index), len(context_index)
        vw = [nv, *hidden]
        cols: dict[str, list[Array]] = {k: [] for k in PicnnLayers.__dataclass_fields__}
        prev = 0
        for i, n in enumerate(widths):
            if i < len(hidden):
                cols["wt"].append(draw((vw[i + 1], vw[i]), False))
                cols["bt"].append(draw((vw[i + 1],), False))
            cols["wz"].append(draw((n, prev), True))
            cols["wzv"].append(draw((prev, vw[i]), False))
            cols["bz"].append(np.abs(draw((prev,), False)) + 0.5)
            cols["wy"].append(draw((n, n_y), mpc))
            cols["wyv"].append(draw((n_y, vw[i]), False))
            cols["by"].append(np.abs(draw((n_y,), False)) + 0.5)
            cols["wv"].append(draw((n, vw[i]), False))
            cols["b"].append(draw((n,), False))
            prev = n
        layers = PicnnLayers(**{k: tuple(v) for k, v in cols.items()})
        if leak is not None and leak.slope_cap is not None:
            layers = cap_temperature_slope(
                layers,
                tuple(convex_index),
                np.asarray(input_std, dtype=np.float64),
                schema,
                output_scale_k,
                leak.slope_cap * leak.restoring,
            )
    return ICNN(
        arch=arch,
        variant=variant,
        step_minutes=step_minutes,
        convex_index=tuple(convex_index),
        context_index=tuple(context_index),
        input_mean=np.asarray(input_mean, dtype=np.float64),
        input_std=np.asarray(input_std, dtype=np.float64),
        output_scale_k=output_scale_k,
        beta_k=beta_k,
        layers=layers,
        schema=schema,
        leak=leak,
    )


def cap_temperature_slope(
    layers: PicnnLayers,
    convex_index: tuple[int, ...],
    input_std: Array,
    schema: FeatureSchema,
    output_scale_k: float,
    cap: float,
) -> PicnnLayers:
    """``layers`` with the temperature columns of every Wy scaled so that the slope bound is at
    most ``cap`` (``leak.temperature_slope_bound`` is homogeneous of degree one in them)."""
    bound = temperature_slope_bound(
        layers.wz, layers.wy, convex_index, input_std, schema, output_scale_k
    )
    if bound <= cap:
        return layers
    factor = cap / bound * (1.0 - 1e-12)
    cols = temperature_columns(convex_index, schema)
    wy = []
    for w in layers.wy:
        scaled = w.copy()
        scaled[:, cols] *= factor
        wy.append(scaled)
    return dataclasses.replace(layers, wy=tuple(wy))
