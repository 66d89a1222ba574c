"""Input convex networks of the room and what they are built from: feature schemas, the
networks (FICNN, PICNN and the leak forms) and the linear baseline behind one ``StepModel``,
multi-step rollouts, artifacts, measurement tables; and training (torch, the ``train`` extra).

Each name is imported on first use: the prediction side (``ICNN``, ``Horizon``, ``load``) needs
numpy only; the training names (``train_model``, ``fit``, ``cross_validate``) bring torch. A
function named as its submodule stays there: ``models.icnn.rollout.rollout``.
"""

# ruff: noqa: F401  (the TYPE_CHECKING imports give the lazy names their types)
from __future__ import annotations

from typing import TYPE_CHECKING

from models.exports import lazy_exports

if TYPE_CHECKING:
    from models.icnn.armax import ArxModel, fit_arx
    from models.icnn.artifact import LoadedModel, ModelMetadata, load, save
    from models.icnn.crossval import CvResult, CvSettings, cross_validate
    from models.icnn.dataset import (
        GridData,
        MeasurementTable,
        load_base_grid,
        read_measurement_table,
        to_base_grid,
    )
    from models.icnn.forms import FitSettings, TrainedModel, form_name, train_model
    from models.icnn.leak import Leak
    from models.icnn.model import StepModel
    from models.icnn.network import ICNN, random_icnn
    from models.icnn.rollout import Horizon, HorizonStep, RolloutResult, RolloutWindow
    from models.icnn.schema import FeatureSchema, schema_for
    from models.icnn.training import TrainingConfig, fit

#: every public name and the module that defines it, imported on first use
_EXPORTS: dict[str, str] = {
    "ICNN": "models.icnn.network",
    "random_icnn": "models.icnn.network",
    "StepModel": "models.icnn.model",
    "ArxModel": "models.icnn.armax",
    "fit_arx": "models.icnn.armax",
    "Leak": "models.icnn.leak",
    "FeatureSchema": "models.icnn.schema",
    "schema_for": "models.icnn.schema",
    "Horizon": "models.icnn.rollout",
    "HorizonStep": "models.icnn.rollout",
    "RolloutResult": "models.icnn.rollout",
    "RolloutWindow": "models.icnn.rollout",
    "LoadedModel": "models.icnn.artifact",
    "ModelMetadata": "models.icnn.artifact",
    "load": "models.icnn.artifact",
    "save": "models.icnn.artifact",
    "GridData": "models.icnn.dataset",
    "MeasurementTable": "models.icnn.dataset",
    "load_base_grid": "models.icnn.dataset",
    "read_measurement_table": "models.icnn.dataset",
    "to_base_grid": "models.icnn.dataset",
    "FitSettings": "models.icnn.forms",
    "TrainedModel": "models.icnn.forms",
    "form_name": "models.icnn.forms",
    "train_model": "models.icnn.forms",
    "TrainingConfig": "models.icnn.training",
    "fit": "models.icnn.training",
    "CvResult": "models.icnn.crossval",
    "CvSettings": "models.icnn.crossval",
    "cross_validate": "models.icnn.crossval",
}
__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
