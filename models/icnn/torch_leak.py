"""The leak forms in torch: a PICNN over a levels schema plus leak terms (``models.icnn.leak``).

``dT = leak_row(softmax) @ x + sigma * relu(a_L) - beta``. The leak coefficients are the last
entries of a softmax over ``1 + n_targets`` logits per member (the first is the weight of
"stay"), so ``a, b, c >= 0`` and ``a + b + sum c < 1`` hold for every value of the logits; they
are read through the softmax in one place only (``to_numpy``). The stable variants cap f's
temperature slope by projection: after every optimiser step the temperature columns of every
``Wy`` are scaled by ``min(1, cap / S)``, ``S`` the slope bound and ``cap = slope_cap * (a + b)``,
which meets the cap exactly and leaves a network inside it alone.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from models.icnn.leak import Leak, leak_basis, temperature_columns
from models.icnn.network import ICNN
from models.icnn.torch_icnn import DTYPE, PICNN, _numpy

#: initial leak share of each target per base period of the step (20 minutes)
INITIAL_SHARE_PER_PERIOD = 0.02
INITIAL_SHARE_MAX = 0.2


class LeakPICNN(PICNN):
    """PICNN ensemble with leak terms; variants "leak", "stable" and "mass" (see module doc).

    ``slope_cap``: the stable variants' cap on f's temperature slope as a share of ``a + b``
    (``Architecture.slope_cap``); None for "leak".
    """

    slope_cap: float | None

    def _build(self) -> None:
        super()._build()
        variant = self.architecture.variant
        self.slope_cap = self.architecture.slope_cap if variant != "leak" else None
        basis = leak_basis(self.schema)
        self.leak_basis: Tensor
        self.register_buffer("leak_basis", torch.tensor(basis, dtype=DTYPE))
        periods = self.architecture.step_minutes // 20
        share = min(INITIAL_SHARE_MAX, INITIAL_SHARE_PER_PERIOD * periods)
        n_targets = basis.shape[0]
        stay = 1.0 - share * n_targets
        logits = np.log(np.array([stay, *([share] * n_targets)]))
        self.leak_logits = nn.Parameter(
            torch.tensor(np.tile(logits, (self.members, 1)), dtype=DTYPE)
        )
        cols = temperature_columns(self.convex_index, self.schema)
        self._temperature_cols = torch.tensor(cols, dtype=torch.long)
        features = [self.convex_index[p] for p in cols]
        self._temperature_features = torch.tensor(features, dtype=torch.long)

    # -- the leak ---------------------------------------------------------------------------
    def leak_coefficients(self) -> Tensor:
        """(a, b, c ...) of every member, shape (E, n_targets)."""
        return torch.softmax(self.leak_logits, dim=1)[:, 1:]

    def leak_term(self, features: Tensor) -> Tensor:
        """``leak_row @ x`` of every member for raw features (B, F) or (E, B, F): (E, B)."""
        x = features if features.dim() == 3 else features.expand(self.members, -1, -1)
        row = self.leak_coefficients() @ self.leak_basis  # (E, F)
        return torch.einsum("ebf,ef->eb", x, row)

    def forward(self, features: Tensor) -> Tensor:
        """dT in K, shape (E, B): the leak plus the network."""
        return super().forward(features) + self.leak_term(features)

    @torch.no_grad()
    def calibrate_output_(self, features: Tensor, target_k: Tensor) -> None:
        """As ``PICNN.calibrate_output_``, for what the leak leaves to the network."""
        leak = self.leak_term(features)
        t = target_k if target_k.dim() == 2 else target_k.expand(self.members, -1)
        super().calibrate_output_(features, t - leak)

    # -- the slope cap -------------------------------------------------------------------------
    def temperature_slope_bound(self) -> Tensor:
        """``models.icnn.leak.temperature_slope_bound`` of every member, shape (E,)."""
        d = torch.zeros((self.members, self.n_convex), dtype=DTYPE)
        d[:, self._temperature_cols] = 1.0 / self.input_std[:, self._temperature_features]
        v = torch.zeros((self.members, 0), dtype=DTYPE)
        for i, w in enumerate(self.main_weights()):
            nz = self.z_widths[i]
            v = torch.einsum("ei,eio->eo", v, w[:, :nz, :]) + torch.einsum(
                "ey,eyo->eo", d, w[:, nz:, :]
            )
        return self.output_scale_k * v[:, 0]

    @torch.no_grad()
    def project_(self) -> None:
        """Clamp Wz, Wy at 0; for the stable variants, scale onto the slope cap."""
        super().project_()
        if self.slope_cap is None:
            return
        coefficients = self.leak_coefficients()
        cap = self.slope_cap * (coefficients[:, 0] + coefficients[:, 1])
        bound = self.temperature_slope_bound()
        factor = torch.where(bound > cap, cap / bound, torch.ones_like(bound))
        rows = self._temperature_cols
        for i, w in enumerate(self.main_weights()):
            index = rows + self.z_widths[i]
            w[:, index, :] *= factor[:, None, None]

    # -- conversion ----------------------------------------------------------------------------
    def _leak(self, member: int) -> Leak | None:
        coefficients = _numpy(self.leak_coefficients()[member])
        return Leak(coefficients=coefficients, slope_cap=self.slope_cap)

    @classmethod
    def from_numpy(cls, icnns: Sequence[ICNN]) -> LeakPICNN:
        """An ensemble whose member e is ``icnns[e]`` (leak forms of one architecture)."""
        module = super().from_numpy(icnns)
        if not isinstance(module, LeakPICNN):  # pragma: no cover
            raise TypeError("expected a LeakPICNN")
        with torch.no_grad():
            for e, model in enumerate(icnns):
                if model.leak is None:
                    raise ValueError(f"network {e}: a leak form without leak terms")
                c = np.asarray(model.leak.coefficients, dtype=np.float64)
                logits = np.log(np.array([1.0 - c.sum(), *c]))
                module.leak_logits[e].copy_(torch.tensor(logits, dtype=DTYPE))
        return module
