"""Tests of models.icnn.artifact: JSON round trip and every refusal."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from models.errors import ArtifactError
from models.icnn import artifact, torch_factory
from models.icnn import features as ft
from models.icnn import torch_icnn as icnn
from models.icnn.network import ICNN, random_icnn

NETWORKS = [("ficnn", "mpc"), ("ficnn", "amos"), ("picnn", "mpc"), ("picnn", "amos")]
MEAN = np.array([200, 200, 200, 0, 0, 0, 7, 0, 0, 0, -0.2])
STD = np.array([150, 150, 150, 0.7, 0.7, 0.5, 3, 0.1, 0.1, 0.1, 0.2])


def net(arch: str, variant: str, seed: int = 0) -> ICNN:
    convex = tuple(range(ft.N_FEATURES)) if arch == "ficnn" else ft.CONVEX_INDEX
    context = () if arch == "ficnn" else ft.CONTEXT_INDEX
    return random_icnn(
        arch,  # type: ignore[arg-type]
        variant,  # type: ignore[arg-type]
        np.random.default_rng(seed),
        step_minutes=180,
        hidden=(8, 8, 8, 8),
        convex_index=convex,
        context_index=context,
        input_mean=MEAN,
        input_std=STD,
        output_scale_k=0.4,
        beta_k=12.0,
    )


def features(n: int = 500) -> np.ndarray:
    return MEAN + STD * np.random.default_rng(9).normal(0, 2, (n, ft.N_FEATURES))


@pytest.mark.parametrize(("arch", "variant"), NETWORKS)
def test_round_trip_predicts_bit_for_bit(tmp_path: Path, arch: str, variant: str) -> None:
    model = net(arch, variant)
    meta = artifact.ModelMetadata(
        training={"samples": 123, "time_range": ["2025-01-01T00:00:00Z", "2025-12-31T00:00:00Z"]},
        metrics={"one_step": 0.01, "6h": float("nan")},
    )
    path = artifact.save(tmp_path / "m.json", model, meta)
    loaded = artifact.load(path)
    x = features()
    np.testing.assert_array_equal(loaded.icnn.predict(x), model.predict(x))
    assert (loaded.icnn.arch, loaded.icnn.variant, loaded.icnn.step_minutes) == (arch, variant, 180)
    assert loaded.icnn.beta_k == 12.0 and loaded.icnn.output_scale_k == 0.4
    assert loaded.icnn.convex_index == model.convex_index
    assert loaded.metadata.training["samples"] == 123
    assert loaded.metadata.metrics == {"one_step": 0.01, "6h": None}  # NaN is stored as null
    assert loaded.metadata.created_at and loaded.metadata.created_at.endswith("Z")


def test_trained_torch_network_round_trips(tmp_path: Path) -> None:
    a = icnn.Architecture.paper("picnn", "mpc", 20)
    module = torch_factory.build(a, input_mean=MEAN, input_std=STD, output_scale_k=0.1, seed=4)
    model = module.to_numpy()
    loaded = artifact.load(artifact.save(tmp_path / "m.json", model))
    np.testing.assert_array_equal(loaded.icnn.predict(features()), model.predict(features()))
    stack0 = model.affine_stack(features(1)[0])
    stack1 = loaded.icnn.affine_stack(features(1)[0])
    for a0, a1 in zip(stack0.b, stack1.b, strict=True):
        np.testing.assert_array_equal(a0, a1)


def document(tmp_path: Path, arch: str = "picnn", variant: str = "mpc") -> dict[str, Any]:
    path = artifact.save(tmp_path / "m.json", net(arch, variant))
    doc: dict[str, Any] = json.loads(path.read_text())
    return doc


def refused(tmp_path: Path, doc: dict[str, Any] | str) -> str:
    path = tmp_path / "edited.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc), encoding="utf-8")
    with pytest.raises(ArtifactError) as info:
        artifact.load(path)
    assert str(path) in str(info.value)
    return str(info.value)


def test_refuses_another_format_version(tmp_path: Path) -> None:
    doc = document(tmp_path)
    doc["format_version"] = 3
    assert "format_version 3" in refused(tmp_path, doc)


def test_files_of_format_version_1_still_load(tmp_path: Path) -> None:
    """The paper's networks saved before the leak forms: no schema key, version 1."""
    doc = document(tmp_path)
    doc["format_version"] = 1
    del doc["features"]["schema"]
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    loaded = artifact.load(path)
    assert loaded.icnn.schema.name == "paper"
    doc["variant"] = "stable"
    assert "'variant'" in refused(tmp_path, doc)


def test_refuses_a_different_feature_schema(tmp_path: Path) -> None:
    doc = document(tmp_path)
    doc["features"]["names"][0] = "solar_now"
    assert "'names'" in refused(tmp_path, doc)
    doc = document(tmp_path)
    doc["features"]["convex_index"] = [5, 6, 7, 8, 9, 10]
    assert "'convex_index'" in refused(tmp_path, doc)


def test_refuses_a_negative_weight_in_an_mpc_network(tmp_path: Path) -> None:
    doc = document(tmp_path, "picnn", "mpc")
    doc["weights"]["wy"][2][0][1] = -0.25
    assert "violate the convexity constraints by 0.25" in refused(tmp_path, doc)
    doc = document(tmp_path, "ficnn", "mpc")
    doc["weights"]["wz"][1][3][2] = -1e-3
    assert "violate" in refused(tmp_path, doc)


def test_accepts_a_negative_y_weight_in_an_amos_network(tmp_path: Path) -> None:
    doc = document(tmp_path, "picnn", "amos")
    doc["weights"]["wy"][2][0][1] = -0.25
    path = tmp_path / "amos.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    assert artifact.load(path).icnn.layers.wy[2][0, 1] == -0.25
    doc["weights"]["wz"][2][0][1] = -0.25  # Wz >= 0 in every variant
    assert "violate" in refused(tmp_path, doc)


def test_refuses_non_finite_numbers(tmp_path: Path) -> None:
    text = json.dumps(document(tmp_path))
    text = text.replace('"beta_k": 12.0', '"beta_k": NaN')
    assert "non-finite number NaN" in refused(tmp_path, text)
    doc = document(tmp_path)
    doc["scaling"]["input_std"][3] = 1e999  # parses as inf
    assert "input_std: non-finite" in refused(
        tmp_path, json.dumps(doc).replace("Infinity", "1e999")
    )


def test_refuses_absurd_magnitudes_and_unbounded_files(tmp_path: Path) -> None:
    doc = document(tmp_path)
    doc["scaling"]["input_std"][3] = 1e308
    assert "input_std: an entry of magnitude 1e+308" in refused(tmp_path, json.dumps(doc))
    doc = document(tmp_path)
    doc["scaling"]["beta_k"] = -1e300
    assert "must be finite and at most" in refused(tmp_path, json.dumps(doc))
    with pytest.raises(ArtifactError, match="not a regular file"):
        artifact.load("/dev/zero")


def test_refuses_wrong_shapes_and_missing_keys(tmp_path: Path) -> None:
    doc = document(tmp_path)
    doc["weights"]["wv"][1] = doc["weights"]["wv"][1][:-1]
    assert "weight wv[1]: expected shape (8, 8), got (7, 8)" in refused(tmp_path, doc)
    doc = document(tmp_path)
    doc["hidden"] = [8, 8, 8]
    assert "weights 'wt': expected 3 layers, got 4" in refused(tmp_path, doc)
    doc = document(tmp_path)
    del doc["weights"]["wyv"]
    assert "missing key 'wyv'" in refused(tmp_path, doc)
    doc = document(tmp_path)
    doc["weights"]["extra"] = []
    assert "unexpected weights ['extra']" in refused(tmp_path, doc)
    doc = document(tmp_path)
    doc["scaling"]["input_mean"] = doc["scaling"]["input_mean"][:10]
    assert "input_mean: expected shape (11,)" in refused(tmp_path, doc)


def test_refuses_what_is_not_an_artifact(tmp_path: Path) -> None:
    assert "not valid JSON" in refused(tmp_path, "{'pickle': True}")
    assert "not valid JSON" in refused(tmp_path, "[" * 100_000)  # nested too deep
    assert "not valid JSON" in refused(tmp_path, '{"format_version": ' + "9" * 5000 + "}")
    assert "expected a JSON object" in refused(tmp_path, "[1, 2]")
    assert "key 'format'" in refused(tmp_path, {"format_version": 1})
    doc = document(tmp_path)
    doc["arch"] = "lstm"
    assert "key 'arch' is 'lstm'" in refused(tmp_path, doc)
    with pytest.raises(ArtifactError, match="cannot read"):
        artifact.load(tmp_path / "absent.json")


def test_refuses_to_save_non_finite_weights(tmp_path: Path) -> None:
    model = net("ficnn", "amos")
    model.layers.wy[0][0, 0] = np.nan
    with pytest.raises(ArtifactError, match="non-finite"):
        artifact.save(tmp_path / "m.json", model)
    assert not (tmp_path / "m.json").exists()
