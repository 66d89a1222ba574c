"""The torch ensemble of an architecture: the one place that picks the class for a form.

FICNN and PICNN (``models.icnn.torch_icnn``) for the paper's variants, LeakPICNN
(``models.icnn.torch_leak``) for the leak forms. The implementations never import this module,
so a form's class is added here without either of them importing the other back.
"""

from __future__ import annotations

from collections.abc import Sequence

from models.icnn.network import ICNN, LEAK_VARIANTS
from models.icnn.torch_icnn import FICNN, PICNN, Architecture, Array
from models.icnn.torch_leak import LeakPICNN


def build(
    architecture: Architecture,
    *,
    members: int = 1,
    input_mean: Array | None = None,
    input_std: Array | None = None,
    output_scale_k: Array | float = 0.1,
    seed: int = 0,
) -> FICNN | PICNN:
    """A freshly initialised ensemble of ``members`` for ``architecture`` (FICNN, PICNN, or
    LeakPICNN for the leak forms)."""
    cls: type[FICNN] | type[PICNN] = FICNN if architecture.arch == "ficnn" else PICNN
    if architecture.variant in LEAK_VARIANTS:
        cls = LeakPICNN
    return cls(
        architecture,
        members=members,
        input_mean=input_mean,
        input_std=input_std,
        output_scale_k=output_scale_k,
        seed=seed,
    )


def from_numpy(icnns: ICNN | Sequence[ICNN]) -> FICNN | PICNN:
    """The torch ensemble of one or several numpy networks of one architecture."""
    models = [icnns] if isinstance(icnns, ICNN) else list(icnns)
    if not models:
        raise ValueError("from_numpy needs at least one network")
    if models[0].variant in LEAK_VARIANTS:
        return LeakPICNN.from_numpy(models)
    return FICNN.from_numpy(models) if models[0].arch == "ficnn" else PICNN.from_numpy(models)
