"""OpenJD job bundles and wedges (no simulation): template schema, wedge expansion, errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from wick.pipeline import farm

ROOT = Path(__file__).resolve().parent.parent
OPENJD = Path(sys.executable).parent / "openjd"

TINY = """
shot:
  name: tiny
  frame_start: 1
  frame_end: 25
  substeps: 2
  device: {device}
liquid:
  particle_radius: 0.02
  capacity: 400
sources:
  - type: box
    lower: [0.0, 0.1, 0.0]
    upper: [0.12, 0.22, 0.12]
colliders:
  - type: plane
    name: ground
"""


@pytest.fixture
def shot(tmp_path):
    p = tmp_path / "tiny.yaml"
    p.write_text(TINY.format(device="cpu"))
    return p


def _bundle(shot, out, *args):
    return subprocess.run([str(Path(sys.executable).parent / "wick"), "farm", "bundle", str(shot), "-o", str(out), *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_two_wedge_bundle_is_valid_openjd(shot, tmp_path):
    out = tmp_path / "bundle"
    farm.write_bundle(shot, out, ["liquid.viscosity=0.01,0.05"], chunk=10)
    t = yaml.safe_load((out / "template.yaml").read_text())
    assert t["specificationVersion"] == "jobtemplate-2023-09"
    assert t["extensions"] == ["TASK_CHUNKING"]
    steps = {s["name"]: s for s in t["steps"]}
    assert list(steps) == ["Simulate", "ExportVolumes", "Assemble"]
    sim = steps["Simulate"]
    assert sim["parameterSpace"]["taskParameterDefinitions"] == [{"name": "Wedge", "type": "INT", "range": [0, 1]}]
    assert sim["script"]["actions"]["onRun"]["cancelation"]["mode"] == "NOTIFY_THEN_TERMINATE"
    assert "hostRequirements" not in sim  # cpu shot: any worker
    ex = steps["ExportVolumes"]
    chunk = ex["parameterSpace"]["taskParameterDefinitions"][1]
    assert chunk["type"] == "CHUNK[INT]" and chunk["range"] == "1-25"
    assert chunk["chunks"] == {"defaultTaskCount": "{{Param.ChunkSize}}", "rangeConstraint": "CONTIGUOUS"}
    assert ex["dependencies"] == [{"dependsOn": "Simulate"}]
    assert steps["Assemble"]["dependencies"] == [{"dependsOn": "ExportVolumes"}]
    # 2 wedges x ceil(25 / 10) chunks
    m = json.loads((out / "bundle.json").read_text())
    assert m["tasks"] == {"Simulate": 2, "ExportVolumes": 6, "Assemble": 2}
    assert json.loads((out / "wedges.json").read_text()) == {"0": {"liquid.viscosity": 0.01},
                                                           "1": {"liquid.viscosity": 0.05}}
    for i, v in enumerate((0.01, 0.05)):
        w = yaml.safe_load((out / "wedges" / f"wedge_{i:04d}.yaml").read_text())
        assert w["liquid"]["viscosity"] == v and w["shot"]["name"] == "tiny"
    pv = yaml.safe_load((out / "parameter_values.yaml").read_text())
    assert {p["name"] for p in pv["parameterValues"]} == {"WickCommand", "BundleDir", "OutputRoot", "ChunkSize"}
    # the openjd CLI agrees
    r = subprocess.run([str(OPENJD), "check", str(out / "template.yaml")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "passes validation" in r.stdout


def test_cuda_shot_requires_a_gpu_worker(tmp_path):
    p = tmp_path / "gpu.yaml"
    p.write_text(TINY.format(device="cuda"))
    out = farm.write_bundle(p, tmp_path / "b", [])
    t = yaml.safe_load((out / "template.yaml").read_text())
    sim = t["steps"][0]
    assert sim["hostRequirements"] == {"amounts": [{"name": "amount.worker.gpu", "min": 1}]}
    assert all("hostRequirements" not in s for s in t["steps"][1:])


def test_product_and_zip_expansion():
    w = farm.expand_wedges(["a.b=1,2", "c=x,y,z"])
    assert [x.set_args for x in w][:4] == [["a.b=1", "c=x"], ["a.b=1", "c=y"], ["a.b=1", "c=z"], ["a.b=2", "c=x"]]
    assert len(w) == 6 and [x.index for x in w] == list(range(6))
    z = farm.expand_wedges(["a.b=1,2", "c=x,y"], zip_mode=True)
    assert [x.values for x in z] == [{"a.b": 1, "c": "x"}, {"a.b": 2, "c": "y"}]
    v = farm.expand_wedges(["world.gravity=[0,-9.81,0],[0,-4,0]"])
    assert [x.values["world.gravity"] for x in v] == [[0, -9.81, 0], [0, -4, 0]]
    with pytest.raises(farm.WedgeError, match="'c'.*equal length"):
        farm.expand_wedges(["a.b=1,2", "c=x,y,z"], zip_mode=True)
    with pytest.raises(farm.WedgeError, match="'a.b'.*more than once"):
        farm.expand_wedges(["a.b=1", "a.b=2"])


@pytest.mark.parametrize("spec,key,why", [
    ("liquid.viscosty=0.01,0.05", "liquid.viscosty", "no config field"),    # unknown key
    ("shot.substeps=4,many", "shot.substeps", "integer"),                    # wrong type
    ("liquid.viscosity=", "liquid.viscosity", "empty value list"),          # empty list
    ("liquid.viscosity=0.1,,0.2", "liquid.viscosity", "empty value list"),  # empty item
])
def test_bad_wedge_exits_2_naming_key(shot, tmp_path, spec, key, why):
    out = tmp_path / "bad"
    r = _bundle(shot, out, "--wedge", "liquid.adhesion=0.01,0.02", "--wedge", spec)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"'{key}'" in r.stderr and why in r.stderr
    assert not out.exists()  # nothing written


def test_bad_chunk_and_bad_shot_exit_2(shot, tmp_path):
    r = _bundle(shot, tmp_path / "b", "--chunk", "0")
    assert r.returncode == 2 and "--chunk" in r.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("shot:\n  fps: -3\n")
    r = _bundle(bad, tmp_path / "b")
    assert r.returncode == 2 and "shot.fps" in r.stderr


def test_invalid_template_is_refused(tmp_path):
    t = farm.build_job_template(name="x", n_wedges=1, frame_start=1, frame_end=4, chunk=2, gpu=False)
    t["steps"][1]["dependencies"] = [{"dependsOn": "Nope"}]
    with pytest.raises(farm.BundleError, match="Nope"):
        farm.validate_job_template(t, {}, tmp_path)
    t = farm.build_job_template(name="x", n_wedges=1, frame_start=1, frame_end=4, chunk=2, gpu=False)
    with pytest.raises(farm.BundleError, match="ChunkSize"):
        farm.validate_job_template(t, {"ChunkSize": 500}, tmp_path)  # over maxValue 150


def test_frame_chunk_parsing():
    assert farm.parse_frame_chunk("1001-1004") == [1001, 1002, 1003, 1004]
    assert farm.parse_frame_chunk("7") == [7]
