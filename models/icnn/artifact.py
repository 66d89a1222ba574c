"""Saving and loading a trained network: one JSON file per model, no pickle.

Loading parses JSON and nothing else (no code in the file is executed), checks the format
version, the feature schema, every shape and number, and the variant's weight constraints, and
refuses with ``ArtifactError`` otherwise. Float64 numbers are written with ``repr``, which
round-trips exactly: a loaded network predicts bit for bit what the saved one did.

Layout (format_version 2)::

    {
      "format": "icnn-mpc-model", "format_version": 2,
      "arch": "picnn", "variant": "mpc", "step_minutes": 20, "hidden": [9, 9, 9, 9],
      "features": {"schema": "paper", "names": [... 11 names ...], "convex_index": [...],
                   "context_index": [...]},
      "scaling": {"input_mean": [...], "input_std": [...], "output_scale_k": .., "beta_k": ..},
      "weights": {"wz": [layer 0, .., layer L], "wy": [...], ...},   # nested lists, row-major
      "leak": {"targets": ["ambient", "neighbor", ..], "coefficients": [..], "slope_cap": 0.5},
      "training": {...}, "metrics": {...}, "created_at": "2026-07-01T12:00:00Z"
    }

``features`` is the schema of ``models.icnn.schema`` (its name, the names and the PICNN's
convex / context split); an FICNN takes every feature as a convex input. Weight names and shapes
are those of ``models.icnn.network.FicnnLayers`` / ``PicnnLayers``. ``leak`` is present for the
leak forms only ("leak", "stable", "mass"; ``slope_cap`` null for "leak"). The linear baseline
(``"arch": "armax", "variant": "physics"``) has no hidden, scaling, weights or leak, but
``"coefficients": {"ambient": .., "neighbor": .., ..}`` (``models.icnn.armax.TERMS``). Files
of format_version 1 (the paper's four networks) load as they are, with the schema "paper".
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from models.errors import ArtifactError
from models.files import MAX_ARTIFACT_BYTES, FileTooLarge, read_bounded
from models.icnn import armax
from models.icnn import features as ft
from models.icnn.armax import ArxModel
from models.icnn.leak import Leak, leak_targets
from models.icnn.network import ICNN, LEAK_VARIANTS, FicnnLayers, PicnnLayers
from models.icnn.schema import PAPER, FeatureSchema, schema_for

FORMAT = "icnn-mpc-model"
FORMAT_VERSION = 2
#: versions this software reads
READABLE_VERSIONS = (1, 2)
NETWORK_VARIANTS = ("mpc", "amos", "leak", "stable", "mass")

#: every model an artifact holds
Model = ICNN | ArxModel

Shape = tuple[int, ...]


@dataclass(frozen=True)
class ModelMetadata:
    """What is stored next to the weights: the training data summary, metrics, creation time."""

    training: Mapping[str, Any] = field(default_factory=dict)
    metrics: Mapping[str, Any] = field(default_factory=dict)
    created_at: str | None = None


@dataclass(frozen=True)
class LoadedModel:
    """A network read from an artifact, and its metadata."""

    icnn: Model
    metadata: ModelMetadata
    path: str


def _jsonable(value: Any) -> Any:
    """Plain JSON types; non-finite floats become None, numpy scalars and arrays lists."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    return str(value)


def expected_shapes(
    arch: str, hidden: tuple[int, ...], schema: FeatureSchema = PAPER
) -> dict[str, list[Shape]]:
    """Weight name -> shape of each layer's array, for ``arch`` with these hidden widths."""
    widths = (*hidden, 1)
    z_in = (0, *hidden)
    depth = len(widths)
    if arch == "ficnn":
        n_y = schema.n_features
        return {
            "wz": [(widths[i], z_in[i]) for i in range(depth)],
            "wy": [(widths[i], n_y) for i in range(depth)],
            "b": [(widths[i],) for i in range(depth)],
        }
    n_y, nv = len(schema.convex_index), len(schema.context_index)
    vw = (nv, *hidden)
    return {
        "wt": [(vw[i + 1], vw[i]) for i in range(len(hidden))],
        "bt": [(vw[i + 1],) for i in range(len(hidden))],
        "wz": [(widths[i], z_in[i]) for i in range(depth)],
        "wzv": [(z_in[i], vw[i]) for i in range(depth)],
        "bz": [(z_in[i],) for i in range(depth)],
        "wy": [(widths[i], n_y) for i in range(depth)],
        "wyv": [(n_y, vw[i]) for i in range(depth)],
        "by": [(n_y,) for i in range(depth)],
        "wv": [(widths[i], vw[i]) for i in range(depth)],
        "b": [(widths[i],) for i in range(depth)],
    }


def hidden_of(model: ICNN) -> tuple[int, ...]:
    """Hidden widths n_1 .. n_L of a network."""
    return tuple(int(b.shape[0]) for b in model.layers.b[:-1])


def _schema_document(schema: FeatureSchema) -> dict[str, Any]:
    return {
        "schema": schema.name,
        "names": list(schema.names),
        "convex_index": list(schema.convex_index),
        "context_index": list(schema.context_index),
    }


def to_document(model: Model, metadata: ModelMetadata | None = None) -> dict[str, Any]:
    """The JSON document of ``model`` (see the module docstring)."""
    meta = metadata or ModelMetadata()
    created = meta.created_at or datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    doc: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "arch": model.arch,
        "variant": model.variant,
        "step_minutes": int(model.step_minutes),
        "features": _schema_document(model.schema),
    }
    if isinstance(model, ArxModel):
        doc["coefficients"] = model.terms()
    else:
        doc.update(_network_document(model))
    doc.update(
        training=_jsonable(meta.training), metrics=_jsonable(meta.metrics), created_at=created
    )
    return doc


def _network_document(model: ICNN) -> dict[str, Any]:
    layers = model.layers
    weights: dict[str, list[Any]] = {}
    for f in fields(layers):
        arrays = getattr(layers, f.name)
        for i, a in enumerate(arrays):
            if not np.all(np.isfinite(a)):
                raise ArtifactError(f"weight {f.name}[{i}] has a non-finite entry; not saved")
        weights[f.name] = [np.asarray(a, dtype=np.float64).tolist() for a in arrays]
    doc: dict[str, Any] = {
        "hidden": list(hidden_of(model)),
        "scaling": {
            "input_mean": model.input_mean.tolist(),
            "input_std": model.input_std.tolist(),
            "output_scale_k": float(model.output_scale_k),
            "beta_k": float(model.beta_k),
        },
        "weights": weights,
    }
    if model.leak is not None:
        doc["leak"] = {
            "targets": list(leak_targets(model.schema)),
            "coefficients": np.asarray(model.leak.coefficients, dtype=np.float64).tolist(),
            "slope_cap": model.leak.slope_cap,
        }
    return doc


def save(path: str | Path, model: Model, metadata: ModelMetadata | None = None) -> Path:
    """Write ``model`` as a JSON artifact (atomically: a partial file never replaces a good one)."""
    out = Path(path)
    text = json.dumps(to_document(model, metadata), allow_nan=False, indent=1)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text + "\n")
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out


# -- loading ---------------------------------------------------------------------------------------
def _reject_constant(token: str) -> float:
    raise ArtifactError(f"non-finite number {token} (only finite numbers are allowed)")


def _get(doc: Mapping[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in doc:
        raise ArtifactError(f"{where}: missing key {key!r}")
    value = doc[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ArtifactError(f"{where}: key {key!r} has the wrong type ({type(value).__name__})")
    return value


#: the largest magnitude of any number in an artifact: trained weights and scalings are many
#: orders below it, and a rollout through layers of larger weights overflows
MAX_ABS_VALUE = 1e9


def _array(value: Any, shape: Shape, name: str) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise ArtifactError(f"{name}: not an array of numbers ({exc})") from None
    if a.size == 0 and math.prod(shape) == 0:
        a = a.reshape(shape)
    if a.shape != shape:
        raise ArtifactError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ArtifactError(f"{name}: non-finite entry")
    if a.size and float(np.max(np.abs(a))) > MAX_ABS_VALUE:
        raise ArtifactError(f"{name}: an entry of magnitude {float(np.max(np.abs(a))):.3g}, "
                            f"beyond {MAX_ABS_VALUE:g} (a model's rollout would overflow)")
    a.flags.writeable = False
    return a


def _check_schema(doc: Mapping[str, Any], where: str, schema: FeatureSchema) -> None:
    given = _get(doc, "features", dict, where)
    expected: dict[str, Any] = {
        "names": list(schema.names),
        "convex_index": list(schema.convex_index),
        "context_index": list(schema.context_index),
    }
    for key, want in expected.items():
        got = given.get(key)
        if got != want:
            raise ArtifactError(
                f"{where}: feature schema key {key!r} is {got!r}, but this software uses "
                f"{want!r}; retrain the model with this version"
            )


def _schema_of(doc: Mapping[str, Any], version: int, step: int, where: str) -> FeatureSchema:
    if version == 1:
        return PAPER
    name = _get(_get(doc, "features", dict, where), "schema", str, f"{where}: features")
    try:
        return schema_for(name, step)
    except ArtifactError as exc:
        raise ArtifactError(f"{where}: features: {exc}") from None


def from_document(doc: Any, where: str = "artifact") -> tuple[Model, ModelMetadata]:
    """Validate a parsed JSON document and build the model (see ``load``)."""
    if not isinstance(doc, dict):
        raise ArtifactError(f"{where}: expected a JSON object at the top level")
    if doc.get("format") != FORMAT:
        raise ArtifactError(f"{where}: key 'format' is {doc.get('format')!r}, expected {FORMAT!r}")
    version = doc.get("format_version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        raise ArtifactError(
            f"{where}: format_version {version!r}; this software reads format_version "
            f"{', '.join(str(v) for v in READABLE_VERSIONS)}"
        )
    arch = _get(doc, "arch", str, where)
    variant = _get(doc, "variant", str, where)
    archs = ("ficnn", "picnn") if version == 1 else ("ficnn", "picnn", "armax")
    variants = ("mpc", "amos") if version == 1 else NETWORK_VARIANTS
    if arch not in archs:
        raise ArtifactError(f"{where}: key 'arch' is {arch!r}, expected one of {archs}")
    if arch == "armax":
        if variant != "physics":
            raise ArtifactError(f"{where}: key 'variant' is {variant!r}, expected 'physics'")
    elif variant not in variants:
        raise ArtifactError(f"{where}: key 'variant' is {variant!r}, expected one of {variants}")
    step = _get(doc, "step_minutes", int, where)
    try:
        ft.periods_of(step)
    except ValueError as exc:
        raise ArtifactError(f"{where}: key 'step_minutes': {exc}") from None
    schema = _schema_of(doc, version, step, where)
    _check_schema(doc, where, schema)
    model: Model
    try:
        if arch == "armax":
            terms = _get(doc, "coefficients", dict, where)
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                       for v in terms.values()):
                raise ArtifactError("armax coefficients must be numbers")
            model = armax.from_terms(step, terms)
        else:
            model = _network_from_document(doc, where, arch, variant, step, schema)
    except ArtifactError as exc:
        message = str(exc)
        prefixed = message if message.startswith(where) else f"{where}: {message}"
        raise ArtifactError(prefixed) from None
    training = doc.get("training", {})
    metrics = doc.get("metrics", {})
    created = doc.get("created_at")
    meta = ModelMetadata(
        training=training if isinstance(training, dict) else {},
        metrics=metrics if isinstance(metrics, dict) else {},
        created_at=created if isinstance(created, str) else None,
    )
    return model, meta


def _network_from_document(
    doc: Mapping[str, Any], where: str, arch: str, variant: str, step: int, schema: FeatureSchema
) -> ICNN:
    hidden_raw = _get(doc, "hidden", list, where)
    if not hidden_raw or not all(
        isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in hidden_raw
    ):
        raise ArtifactError(f"{where}: key 'hidden' must be a list of positive integers")
    hidden = tuple(hidden_raw)
    scaling = _get(doc, "scaling", dict, where)
    n = schema.n_features
    mean = _array(
        _get(scaling, "input_mean", list, f"{where}: scaling"), (n,), f"{where}: input_mean"
    )
    std = _array(_get(scaling, "input_std", list, f"{where}: scaling"), (n,), f"{where}: input_std")
    scale = float(_get(scaling, "output_scale_k", (int, float), f"{where}: scaling"))
    beta = float(_get(scaling, "beta_k", (int, float), f"{where}: scaling"))
    if not (math.isfinite(scale) and math.isfinite(beta)) or max(abs(scale), abs(beta)) > \
            MAX_ABS_VALUE:
        raise ArtifactError(f"{where}: scaling: output_scale_k and beta_k must be finite and "
                            f"at most {MAX_ABS_VALUE:g} in magnitude")
    weights = _get(doc, "weights", dict, where)
    shapes = expected_shapes(arch, hidden, schema)
    extra = sorted(set(weights) - set(shapes))
    if extra:
        raise ArtifactError(f"{where}: unexpected weights {extra} for arch {arch!r}")
    arrays: dict[str, tuple[np.ndarray, ...]] = {}
    for name, layer_shapes in shapes.items():
        layers = _get(weights, name, list, f"{where}: weights")
        if len(layers) != len(layer_shapes):
            raise ArtifactError(
                f"{where}: weights {name!r}: expected {len(layer_shapes)} layers, got {len(layers)}"
            )
        arrays[name] = tuple(
            _array(v, s, f"{where}: weight {name}[{i}]")
            for i, (v, s) in enumerate(zip(layers, layer_shapes, strict=True))
        )
    layer_obj: FicnnLayers | PicnnLayers = (
        FicnnLayers(**arrays) if arch == "ficnn" else PicnnLayers(**arrays)
    )
    convex = tuple(range(n)) if arch == "ficnn" else schema.convex_index
    context = () if arch == "ficnn" else schema.context_index
    return ICNN(
        arch="ficnn" if arch == "ficnn" else "picnn",
        variant=_variant(variant),
        step_minutes=step,
        convex_index=convex,
        context_index=context,
        input_mean=mean,
        input_std=std,
        output_scale_k=scale,
        beta_k=beta,
        layers=layer_obj,
        schema=schema,
        leak=_leak_of(doc, where, variant, schema),
    )


def _variant(text: str) -> Any:
    if text not in NETWORK_VARIANTS:  # pragma: no cover - checked by the caller
        raise ArtifactError(f"unknown variant {text!r}")
    return text


def _leak_of(
    doc: Mapping[str, Any], where: str, variant: str, schema: FeatureSchema
) -> Leak | None:
    if variant not in LEAK_VARIANTS:
        if "leak" in doc:
            raise ArtifactError(f"{where}: key 'leak' belongs to the leak forms, not {variant!r}")
        return None
    leak = _get(doc, "leak", dict, where)
    targets = _get(leak, "targets", list, f"{where}: leak")
    if targets != list(leak_targets(schema)):
        raise ArtifactError(
            f"{where}: leak targets {targets!r}, expected {list(leak_targets(schema))!r}"
        )
    coefficients = _array(
        _get(leak, "coefficients", list, f"{where}: leak"), (len(targets),), f"{where}: leak"
    )
    cap = leak.get("slope_cap")
    if cap is not None and (isinstance(cap, bool) or not isinstance(cap, (int, float))):
        raise ArtifactError(f"{where}: leak: slope_cap must be a number or null")
    return Leak(coefficients=np.array(coefficients), slope_cap=None if cap is None else float(cap))


def load(path: str | Path) -> LoadedModel:
    """Read an artifact; raise ArtifactError naming the key or value that is wrong.

    Refused: unreadable or non-JSON files, what is not a regular file or is larger than
    :data:`models.files.MAX_ARTIFACT_BYTES`, another ``format_version``, a feature schema other
    than ``models.icnn.features``', missing keys, wrong shapes, non-finite numbers, and weights
    that violate the variant's constraints (``network.ICNN`` checks them).
    """
    where = str(path)
    try:
        text = read_bounded(path, MAX_ARTIFACT_BYTES).decode("utf-8")
    except OSError as exc:
        raise ArtifactError(f"{where}: cannot read ({exc.strerror})") from None
    except FileTooLarge as exc:
        raise ArtifactError(f"{where}: cannot read ({exc})") from None
    except UnicodeDecodeError:
        raise ArtifactError(f"{where}: not a UTF-8 text file") from None
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except ArtifactError as exc:  # a NaN or an Infinity
        raise ArtifactError(f"{where}: {exc}") from None
    # ValueError: besides JSONDecodeError, an integer of more than 4300 digits;
    # RecursionError: arrays or objects nested too deep
    except (ValueError, RecursionError) as exc:
        raise ArtifactError(f"{where}: not valid JSON ({str(exc)[:120]})") from None
    model, meta = from_document(doc, where)
    return LoadedModel(icnn=model, metadata=meta, path=where)
