"""The policy file end to end: what train's exporter writes (`export_random`, a seeded random
actor with a full contract) passes the ONNX checker, onnxruntime computes the same actions as
`companion check` (tract), and `companion check` refuses broken files and observations with one
error line and a non-zero exit."""

import json
import os
import subprocess

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from conftest import COMPANION_BIN, ROOT, with_metadata

EXPORT_RANDOM_BIN = os.environ.get(
    "EXPORT_RANDOM_BIN", str(ROOT / "target" / "debug" / "examples" / "export_random"))
LAYOUT_LEN = {"lvs9": 9, "lvs9_alt_vel": 13}


def export_random(path, layout="lvs9", seed=0):
    subprocess.run([EXPORT_RANDOM_BIN, str(path), "--layout", layout, "--seed", str(seed)],
                   check=True, capture_output=True, text=True, timeout=60)
    return path


def check(policy, obs=None, runs=20):
    cmd = [COMPANION_BIN, "check", "--policy", str(policy), "--runs", str(runs)]
    if obs is not None:
        cmd += ["--obs", obs if isinstance(obs, str) else ",".join(repr(float(v)) for v in obs)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


def assert_one_error_line(result, *fragments):
    assert result.returncode != 0, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("layout,seed", [("lvs9", 3), ("lvs9_alt_vel", 4)])
def test_exported_file_passes_the_checker_and_matches_onnxruntime(tmp_path, layout, seed):
    path = export_random(tmp_path / f"{layout}.onnx", layout, seed)
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert model.ir_version == 8
    assert [(o.domain, o.version) for o in model.opset_import] == [("", 17)]
    assert model.producer_name == "train"
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["landing.layout"] == layout
    assert meta["landing.action_frame"] == "local_ned"
    assert meta["provenance.seed"] == str(seed)
    scale = np.array([float(v) for v in meta["landing.action_scale_m_s"].split(",")], np.float32)

    n = LAYOUT_LEN[layout]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    [inp], [out] = session.get_inputs(), session.get_outputs()
    assert (inp.name, inp.shape, out.name, out.shape) == ("obs", ["batch", n], "action", ["batch", 3])
    rng = np.random.default_rng(seed)
    batch = rng.uniform(-1.0, 3.0, size=(6, n)).astype(np.float32)
    expected = session.run(["action"], {"obs": batch})[0]
    for obs, want in zip(batch, expected):
        result = check(path, obs)
        assert result.returncode == 0, result.stderr
        lines = result.stdout.strip().splitlines()
        assert f"layout: {layout} ({n} values: lvs_0," in result.stdout
        assert any(line.startswith("latency of act: median ") for line in lines), result.stdout
        last = json.loads(lines[-1])
        assert set(last) == {"action", "velocity_ned_m_s"}
        action = np.array(last["action"], np.float32)
        assert np.max(np.abs(action - want)) <= 1e-5, (action, want)
        velocity = np.array(last["velocity_ned_m_s"], np.float32)
        assert np.max(np.abs(velocity - np.clip(action, -1, 1) * scale)) <= 1e-6


def test_a_fine_action_scale_bends_the_companions_velocity_to_the_cubic(tmp_path):
    car = with_metadata(export_random(tmp_path / "random.onnx", seed=5), tmp_path / "car.onnx",
                        landing__action_scale_m_s="5,5,1", landing__action_fine_scale_m_s="2,2,1")
    rng = np.random.default_rng(5)
    for obs in rng.uniform(-1.0, 3.0, size=(4, 9)):
        result = check(car, obs)
        assert result.returncode == 0, result.stderr
        assert "action scale: 5,5,1 m/s at a full command, 2,2,1 m/s per unit near zero" in result.stdout
        last = json.loads(result.stdout.strip().splitlines()[-1])
        a = np.clip(np.array(last["action"], np.float64), -1, 1)
        fine, full = np.array([2.0, 2.0, 1.0]), np.array([5.0, 5.0, 1.0])
        want = fine * a + (full - fine) * a**3
        assert np.max(np.abs(np.array(last["velocity_ned_m_s"]) - want)) <= 1e-5, (a, last)
    finer_than_full = with_metadata(car, tmp_path / "bad.onnx", landing__action_fine_scale_m_s="6,2,1")
    assert_one_error_line(check(finer_than_full), "landing.action_fine_scale_m_s",
                          "no fine scale may exceed its action scale")


def test_the_ugv_track_base_is_named_and_an_unknown_base_refused(tmp_path):
    on_track = with_metadata(export_random(tmp_path / "random.onnx", seed=6), tmp_path / "track.onnx",
                             landing__action_scale_m_s="5,5,1", landing__action_base="ugv_track")
    obs = np.random.default_rng(6).uniform(-1.0, 3.0, size=9)
    result = check(on_track, obs)
    assert result.returncode == 0, result.stderr
    assert "action base: ugv_track (north and east added to the UGV velocity" in result.stdout
    last = json.loads(result.stdout.strip().splitlines()[-1])
    # The first frame: no UGV seen yet, so the base is zero and the velocity the action's own.
    a = np.clip(np.array(last["action"], np.float32), -1, 1)
    assert np.max(np.abs(np.array(last["velocity_ned_m_s"]) - a * [5.0, 5.0, 1.0])) <= 1e-5
    unknown = with_metadata(on_track, tmp_path / "bad.onnx", landing__action_base="velocity")
    assert_one_error_line(check(unknown), "landing.action_base", "unknown base", "zero, ugv_track")


def test_check_refuses_a_file_that_is_not_onnx(tmp_path):
    path = tmp_path / "notes.onnx"
    path.write_text("not a model, just text\n")
    result = check(path)
    assert_one_error_line(result, "not an ONNX model", "notes.onnx")
    assert result.stdout == ""
    assert_one_error_line(check(tmp_path / "missing.onnx"), "cannot read policy", "missing.onnx")


def test_check_refuses_a_wrong_shape_model(tmp_path):
    """A model built with onnx's own helper: a full lvs9 contract, but 5 inputs."""
    reference = onnx.load(str(export_random(tmp_path / "good.onnx")))
    weight = helper.make_tensor("w", TensorProto.FLOAT, [3, 5], np.full(15, 0.1, np.float32))
    bias = helper.make_tensor("b", TensorProto.FLOAT, [3], np.zeros(3, np.float32))
    graph = helper.make_graph(
        [helper.make_node("Gemm", ["obs", "w", "b"], ["z"], transB=1),
         helper.make_node("Tanh", ["z"], ["action"])],
        "wrong_width",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", 5])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 3])],
        [weight, bias])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for p in reference.metadata_props:
        model.metadata_props.add(key=p.key, value=p.value)
    onnx.checker.check_model(model)
    path = tmp_path / "wrong_width.onnx"
    onnx.save(model, str(path))
    assert session_width(path) == 5  # onnxruntime takes it: only the contract says it is wrong
    assert_one_error_line(check(path), "wrong_width.onnx", "input `obs`", "expected [batch, 9]",
                          "found [?, 5]")


def session_width(path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).get_inputs()[0].shape[1]


def test_check_refuses_bad_observations(tmp_path):
    path = export_random(tmp_path / "p.onnx")
    assert_one_error_line(check(path, [0.5] * 8), "has 8 values, the layout lvs9 needs 9")
    assert_one_error_line(check(path, "0.1,0.2,x,0.4,0.5,0.6,0.7,0.8,0.9"), "--obs: value 2", '"x"')
    assert_one_error_line(check(path, "0.1,0.2,nan,0.4,0.5,0.6,0.7,0.8,0.9"), "--obs: value 2")
    ok = check(path, "-0.5,0,0,0,1,0,0,0,0")
    assert ok.returncode == 0, ok.stderr
    assert set(json.loads(ok.stdout.strip().splitlines()[-1])) == {"action", "velocity_ned_m_s"}
