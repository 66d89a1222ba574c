"""What every step model offers the rollouts, the MPC and the artifacts: ``StepModel``.

The networks (``network.ICNN``: the paper's FICNN / PICNN and the leak forms) and the linear
baseline (``armax.ArxModel``) predict the room temperature change over one step of
``step_minutes`` from the features of their ``schema``; ``affine_stack`` fixes the context and
returns the max-affine form the exact solver builds its QP from.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from models.icnn.network import AffineStack
from models.icnn.schema import FeatureSchema

Array = NDArray[np.float64]


class StepModel(Protocol):
    """A model of one sampling time, as the rollouts and the MPC use it."""

    @property
    def arch(self) -> str:
        """"ficnn", "picnn" or "armax"."""
        ...

    @property
    def variant(self) -> str:
        """"mpc", "amos", "leak", "stable", "mass" or "physics"."""
        ...

    @property
    def step_minutes(self) -> int: ...

    @property
    def schema(self) -> FeatureSchema: ...

    @property
    def name(self) -> str:
        """e.g. "picnn-mpc", "picnn-stable", "armax"."""
        ...

    @property
    def rollout_convex(self) -> bool:
        """Convex and non-decreasing in the heat and the convex state along rollouts."""
        ...

    @property
    def stable_by_construction(self) -> bool:
        """The free response decays from every state, whatever the weights learnt."""
        ...

    def predict(self, features: Array) -> Array:
        """dT in K for features (batch, F); returns (batch,)."""
        ...

    def affine_stack(self, context_features: Array) -> AffineStack:
        """The model with its context fixed at one feature vector (F,)."""
        ...
