"""Hostile shot configs and --set overrides (hypothesis, bounded and derandomized).

Properties, for any generated input:
* ``load_config`` returns a ShotConfig or raises ConfigError; a ConfigError about a YAML
  mapping's content names the key;
* ``wick validate`` (``wick.pipeline.cli.main``) returns 0 or 2, never prints a traceback, and
  finishes quickly (no hang, no runaway sampling);
* no YAML tag executes code; no validated config names an output folder outside the output root.
"""

import os
import string
import time
import typing
from pathlib import Path

import pytest
import yaml
from pydantic import BaseModel

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from wick.pipeline import config as C  # noqa: E402
from wick.pipeline.cli import main  # noqa: E402
from wick.pipeline.config import ConfigError, ShotConfig, load_config  # noqa: E402
from wick.pipeline.runner import output_dir  # noqa: E402

SETTINGS = dict(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.filter_too_much, HealthCheck.data_too_large])
SLOW_EXAMPLE_S = 20.0
"""An example slower than this counts as a hang."""

# ---------------------------------------------------------------------------------------
# value strategies
# ---------------------------------------------------------------------------------------
SPECIAL_STRINGS = ["", " ", "..", ".", "../..", "/etc", "/tmp/x", "~", "~/x", "a/../../b", "a\\..\\..\\b",
                   "a\x00b", "\x7f", "\n", "%s%s%n", "{{x}}", "$(touch pwned)", "`id`", "名前", "ａ",
                   "!!python/object/apply:os.system", "*a", "&a", "null", "yes", "1e400", "-0", "0x1F",
                   "x" * 300]
SPECIAL_NUMBERS = [0, -1, 1, 2, 3, 7, 64, 1001, 4096, 4097, 2 ** 31, 2 ** 63, 10 ** 30, -10 ** 30,
                   0.0, -0.0, 1e-300, 1e-6, 1e-5, 0.5, 0.999999, 1.0000001, 1e6, 1e9, 1e300,
                   float("nan"), float("inf"), float("-inf")]

scalars = st.one_of(
    st.none(), st.booleans(), st.sampled_from(SPECIAL_NUMBERS), st.sampled_from(SPECIAL_STRINGS),
    st.integers(-10 ** 6, 10 ** 6), st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.text(max_size=12),
)
anything = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(string.ascii_lowercase + "_.", max_size=8), inner,
                                                 max_size=4)), max_leaves=12)


def _unwrap(tp):
    while typing.get_origin(tp) is typing.Annotated:
        tp = typing.get_args(tp)[0]
    return tp


def plausible(tp, depth=0):
    """A strategy of values near the schema type `tp` (right shape, hostile magnitudes)."""
    tp = _unwrap(tp)
    origin = typing.get_origin(tp)
    if origin is typing.Union or str(origin) == "types.UnionType":
        return st.one_of([plausible(a, depth) for a in typing.get_args(tp)])
    if origin is typing.Literal:
        return st.one_of(st.sampled_from(list(typing.get_args(tp))), scalars)
    if origin is tuple:
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return st.one_of(st.tuples(*[plausible(a, depth) for a in args]).map(list),
                         st.lists(scalars, max_size=4))
    if origin is list:
        (inner,) = typing.get_args(tp) or (typing.Any,)
        return st.lists(plausible(inner, depth + 1), max_size=2)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        if depth > 3:
            return st.just({})
        return model_dicts(tp, depth + 1)
    if tp is type(None):
        return st.none()
    if tp is bool:
        return st.one_of(st.booleans(), scalars)
    if tp is int:
        return st.one_of(st.sampled_from([0, 1, 2, 3, 8, 64, 1001, 1048, 2 ** 31, -1, 10 ** 8, 10 ** 30]),
                         st.integers(-100, 5000), scalars)
    if tp is float:
        return st.one_of(st.sampled_from(SPECIAL_NUMBERS), st.floats(-1e3, 1e3), scalars)
    if tp is str:
        return st.one_of(st.sampled_from(SPECIAL_STRINGS + ["shot", "a_b", "ok.usda", "/World/x"]),
                         st.text(max_size=20), scalars)
    return anything


def model_dicts(model, depth=0):
    """Dicts with a random subset of the model's fields (plausible values) and maybe a stray key."""
    fields = {n: f.annotation for n, f in model.model_fields.items()}
    return st.builds(
        lambda picked, stray: {**picked, **stray},
        st.fixed_dictionaries({}, optional={n: plausible(a, depth) for n, a in fields.items()}),
        st.dictionaries(st.sampled_from(["frobnicate", "Shot", "name ", "1", "__class__"]), anything, max_size=1),
    )


configs = model_dicts(ShotConfig)

# Discriminated list items: always tag them so the nested schema is exercised.
_items = {
    "sources": [C.BoxSourceCfg, C.SphereSourceCfg, C.NozzleSourceCfg],
    "colliders": [C.PlaneColliderCfg, C.BoxColliderCfg, C.SphereColliderCfg, C.UsdColliderCfg],
}


@st.composite
def tagged_configs(draw):
    cfg = draw(configs)
    for key, models in _items.items():
        if draw(st.booleans()):
            m = draw(st.sampled_from(models))
            item = draw(model_dicts(m))
            item["type"] = m.model_fields["type"].annotation.__args__[0]
            cfg[key] = [item]
    if draw(st.booleans()):
        cloth = draw(model_dicts(C.ClothCfg))
        cloth.setdefault("name", "sheet")
        cloth["grid"] = draw(model_dicts(C.GridClothCfg))
        cloth.pop("usd", None)
        cfg["cloths"] = [cloth]
    return cfg


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------
def _validate_file(path, capsys, overrides=()):
    args = ["validate", str(path)]
    for o in overrides:
        args += ["--set", o]
    t0 = time.perf_counter()
    rc = main(args)
    dt = time.perf_counter() - t0
    out = capsys.readouterr()
    assert rc in (0, 2), (rc, out.err[-2000:])
    assert "Traceback" not in out.err, out.err[-2000:]
    if rc == 2:
        assert out.err.startswith("wick: error: "), out.err
    assert dt < SLOW_EXAMPLE_S, f"validate took {dt:.1f} s"
    return rc, out


def _check_load(path, overrides=(), mapping=True):
    """load_config returns a ShotConfig or raises a ConfigError naming the key."""
    try:
        cfg = load_config(path, list(overrides))
    except ConfigError as e:
        if mapping:
            assert e.key or e.file == "--set" or "YAML" in str(e) or "alias" in str(e), str(e)
        return None
    assert isinstance(cfg, ShotConfig)
    return cfg


def _assert_output_inside(cfg, root):
    out = (root / output_dir(cfg, None)).resolve()
    assert out == root.resolve() or root.resolve() in out.parents, f"{cfg.output.dir!r} -> {out}"


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


# ---------------------------------------------------------------------------------------
# properties
# ---------------------------------------------------------------------------------------
@settings(max_examples=250, **SETTINGS)
@given(data=tagged_configs())
def test_schema_shaped_configs_validate_or_name_the_key(data, workdir, capsys):
    p = workdir / "shot.yaml"
    p.write_text(yaml.safe_dump(data, allow_unicode=True))
    cfg = _check_load(p)
    if cfg is not None:
        _assert_output_inside(cfg, workdir)
        assert cfg.shot.frame_end >= cfg.shot.frame_start
    _validate_file(p, capsys)


YAML_TOKENS = ["{", "}", "[", "]", ": ", ":", "- ", ", ", "\n", "  ", "&a ", "*a", "&b ", "*b", "<<: ", "? ",
               "|", ">", "'", '"', "#", "---\n", "...\n", "%YAML 1.1\n", "!!str ", "!!int ", "!!binary ",
               "!!python/object/apply:os.system ", "!!python/name:os.system ", "!!set ", "!custom ",
               "shot", "name", "fps", "liquid", "capacity", "output", "dir", "sources", "type", "box",
               "cloths", "grid", "resolution", "1e400", ".nan", "-.inf", "0x10", "0o7", "1_000", "~", "null",
               "yes", "..", "/etc", "\t", "\x00", "\ufeff", "é"]


@settings(max_examples=300, **SETTINGS)
@given(parts=st.lists(st.sampled_from(YAML_TOKENS), max_size=40), tail=st.text(max_size=20))
def test_raw_yaml_text_never_crashes(parts, tail, workdir, capsys):
    p = workdir / "raw.yaml"
    p.write_bytes(("".join(parts) + tail).encode("utf-8", "surrogatepass"))
    _check_load(p, mapping=False)
    _validate_file(p, capsys)


def _leaf_paths(model=ShotConfig, prefix=()):
    out = []
    for name, f in model.model_fields.items():
        tp = _unwrap(f.annotation)
        args = [a for a in typing.get_args(tp) if isinstance(_unwrap(a), type)]
        sub = [_unwrap(a) for a in args if issubclass(_unwrap(a), BaseModel)]
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            out += _leaf_paths(tp, prefix + (name,))
        elif sub and typing.get_origin(tp) is list:
            for m in sub:
                out += _leaf_paths(m, prefix + (name, "0"))
        else:
            out.append(".".join(prefix + (name,)))
            if typing.get_origin(tp) is tuple:
                out.append(".".join(prefix + (name, "1")))
    return sorted(set(out))


LEAVES = _leaf_paths() + ["cloths.0.grid.resolution", "cloths.0.grid.size.0", "sources.0.radius"]
BASE = """
shot: {name: base, frame_start: 1, frame_end: 3, substeps: 1, device: cpu}
liquid: {particle_radius: 0.02, capacity: 500}
sources: [{type: sphere, center: [0, 0.5, 0], radius: 0.05}]
colliders: [{type: plane, name: floor, size: 1.0}]
cloths: [{name: sheet, grid: {size: [0.4, 0.4], resolution: [6, 6], center: [0, 0.3, 0]}}]
"""
VALUE_TEXTS = ["0.01", "0.3", "2", "8", "true", "false", "[0.1, 0.2, 0.3]", "[8, 8]", "[0.5, 0.5]", "Z", "box",
               "1", "-1", "0", "0.5", "1e400", ".nan", "-.inf", "2147483648", "99999999999999999999",
               "[1, 2]", "[1, 2, 3]", "[0, .inf, 0]", "{a: 1}", "x", "''", "..", "/abs", "~", "a/../../b",
               "true", "null", "!!python/object/apply:os.system ['touch pwned']", "&a [*a]", "[", "{", "]",
               "'unterminated", "\"\\x00\"", "4096", "[4096, 4096]", "[1024, 1025]", "1e-300", "1e300"]


@settings(max_examples=300, **SETTINGS)
@given(key=st.one_of(st.sampled_from(LEAVES), st.text(string.ascii_lowercase + "._0123456789", max_size=24)),
       value=st.one_of(st.sampled_from(VALUE_TEXTS), st.text(max_size=16)),
       sep=st.sampled_from(["=", "==", " = ", ""]))
def test_set_overrides_validate_or_name_the_key(key, value, sep, workdir, capsys):
    p = workdir / "base.yaml"
    if not p.exists():
        p.write_text(BASE)
    ov = f"{key}{sep}{value}"
    if "\x00" in ov:  # argv cannot hold NUL
        return
    cfg = _check_load(p, [ov])
    if cfg is not None:
        _assert_output_inside(cfg, workdir)
    _validate_file(p, capsys, [ov])
    assert not (workdir / "pwned").exists()


@settings(max_examples=200, **SETTINGS)
@given(segments=st.lists(st.sampled_from(["..", ".", "a", "b.c", "/", "\\", "~", "", " ", "..."]),
                         min_size=1, max_size=6),
       name=st.one_of(st.sampled_from([".", "..", "...", ".a", "a..", "-x", "a/b", "a\\b"]), st.text(max_size=8)),
       allow=st.booleans())
def test_no_output_path_outside_the_root(segments, name, allow, workdir):
    p = workdir / "paths.yaml"
    data = {"shot": {"name": name}, "output": {"dir": "/".join(segments) if segments[0] != "/" else
                                               "/" + "/".join(segments[1:]),
                                               "allow_absolute_paths": allow}}
    p.write_text(yaml.safe_dump(data))
    try:
        cfg = load_config(p)
    except ConfigError as e:
        assert e.key and (e.key.startswith("output") or e.key.startswith("shot.name")), str(e)
        return
    if cfg.output.allow_absolute_paths and Path(cfg.output.dir).is_absolute():
        return  # explicitly allowed
    _assert_output_inside(cfg, workdir)
    cfg.output.dir = None  # the default out/<shot> must be inside too
    _assert_output_inside(cfg, workdir)


def _models_in(tp):
    """BaseModel classes an annotation holds (through Optional, list, Union, Annotated)."""
    tp = _unwrap(tp)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return [tp]
    out = []
    for a in typing.get_args(tp):
        out += _models_in(a)
    return out


def _field_at(path):
    """pydantic FieldInfo of a dotted leaf path of the schema (list indices skipped), or None."""
    models, f = [ShotConfig], None
    for part in path.split("."):
        if part.isdigit():
            continue
        hits = [m for m in models if part in m.model_fields]
        if not hits:
            return f if f is not None and not models else None
        f = hits[0].model_fields[part]
        models = _models_in(f.annotation)
    return f


def boundary_values(f):
    """Values at and just across a field's bounds, its default, and nearby."""
    vals = []
    for m in getattr(f, "metadata", []):
        for attr in ("gt", "ge", "lt", "le"):
            v = getattr(m, attr, None)
            if v is not None:
                eps = max(abs(v) * 1e-6, 1e-9) if isinstance(v, float) else 1
                vals += [v, v - eps, v + eps]
    d = getattr(f, "default", None)
    if isinstance(d, (int, float)) and not isinstance(d, bool):
        vals += [d, d * 2, d / 2, -d]
    return vals or [0, 1, -1, 0.5]


BASE_DATA = yaml.safe_load(BASE)
SOURCE_PLANE_CLOTH_LEAVES = [p for p in LEAVES if p.split(".")[0] in
                             ("shot", "world", "liquid", "cloth_solver", "collision", "porous", "output")] + [
    "sources.0.center.1", "sources.0.radius", "sources.0.velocity.0", "colliders.0.size", "colliders.0.friction",
    "colliders.0.normal.1", "cloths.0.grid.size.0", "cloths.0.grid.resolution.1", "cloths.0.grid.center.2",
    "cloths.0.material.porosity", "cloths.0.material.stretch_limit", "cloths.0.initial_saturation",
    "cloths.0.pins.indices.0"]


def _set_path(data, path, value):
    parts = [int(p) if p.isdigit() else p for p in path.split(".")]
    cur = data
    for k, nxt in zip(parts[:-1], parts[1:]):
        if isinstance(cur, list):
            while len(cur) <= k:
                cur.append({} if not isinstance(nxt, int) else [])
            cur = cur[k]
        else:
            if k not in cur or not isinstance(cur[k], (dict, list)):
                cur[k] = [] if isinstance(nxt, int) else {}
            cur = cur[k]
    last = parts[-1]
    if isinstance(cur, list):
        while len(cur) <= last:
            cur.append(0)
    cur[last] = value


@st.composite
def mutations(draw):
    """1-3 (leaf path, value) changes of a valid base shot, values at and across the bounds."""
    out = []
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(SOURCE_PLANE_CLOTH_LEAVES))
        f = _field_at(path)
        tp = _unwrap(f.annotation) if f is not None else None
        if path.split(".")[-1].isdigit() or typing.get_origin(tp) is tuple:
            value = draw(st.one_of(st.sampled_from([0.0, 0.3, -0.3, 1e-9, 5.0, 1e6, 1e6 + 1, 2, 4096, 1025]), scalars))
        else:
            value = draw(st.one_of(st.sampled_from(boundary_values(f)), plausible(f.annotation)))
        out.append((path, value))
    return out


@settings(max_examples=300, **SETTINGS)
@given(muts=mutations())
def test_mutated_valid_shot_validates_or_names_a_mutated_key(muts, workdir, capsys):
    import copy

    data = copy.deepcopy(BASE_DATA)
    for path, value in muts:
        _set_path(data, path, value)
    p = workdir / "mut.yaml"
    p.write_text(yaml.safe_dump(data, allow_unicode=True))
    try:
        cfg = load_config(p)
    except ConfigError as e:
        assert e.key, str(e)
        k = e.key.split(".")
        # the key named is a changed key, a section holding one (cross-field checks), or a
        # sibling / child under a changed key's parent (a vector whose component changed)
        def related(path):
            pp = path.split(".")
            return pp[: len(k)] == k or k[: len(pp) - 1] == pp[:-1]

        assert any(related(path) for path, _ in muts), (str(e), muts)
        cfg = None
    if cfg is not None:
        _assert_output_inside(cfg, workdir)
    _validate_file(p, capsys)


# ---------------------------------------------------------------------------------------
# fixed hostile inputs
# ---------------------------------------------------------------------------------------
PY_TAGS = [
    "shot: !!python/object/apply:os.system ['touch {s}']\n",
    "shot: !!python/object/new:subprocess.Popen [['touch', '{s}']]\n",
    "shot: !!python/name:os.system\n",
    "shot: !!python/module:os\n",
    "shot: {{name: !!python/object/apply:builtins.eval ['open(\"{s}\", \"w\")']}}\n",
    "!!python/object/apply:os.system ['touch {s}']\n",
]


@pytest.mark.parametrize("tmpl", PY_TAGS)
def test_python_tags_never_execute(tmpl, workdir, capsys):
    sentinel = workdir / "executed"
    p = workdir / "code.yaml"
    p.write_text(tmpl.format(s=sentinel))
    with pytest.raises(ConfigError):
        load_config(p)
    rc, out = _validate_file(p, capsys)
    assert rc == 2
    base = workdir / "ok.yaml"
    base.write_text("shot: {name: ok}\n")
    rc, out = _validate_file(base, capsys, [f"shot.name=!!python/object/apply:os.system ['touch {sentinel}']"])
    assert rc == 2 and "shot.name" in out.err
    assert not sentinel.exists()


def test_bombs_and_huge_inputs_refused_quickly(workdir, capsys):
    cases = {
        # billion laughs (aliases) and a quadratic blow-up through merge keys
        "laughs.yaml": "a: &a [x,x,x,x,x,x,x,x,x,x]\n" + "".join(
            f"{c}: &{c} [*{p},*{p},*{p},*{p},*{p},*{p},*{p},*{p},*{p},*{p}]\n" for p, c in zip("abcdefgh", "bcdefghi")),
        "merge.yaml": "base: &b {fps: 30}\n" + "".join(f"s{i}: {{<<: *b}}\n" for i in range(150)),
        "scalar.yaml": "shot: {name: '" + "a" * (C.MAX_SCALAR_CHARS + 1) + "'}\n",
        "key.yaml": "b" * (C.MAX_SCALAR_CHARS + 1) + ": 1\n",
        "deep.yaml": "shot: " + "[" * 5000 + "]" * 5000 + "\n",
        "deepmap.yaml": "shot: " + "{a: " * 3000 + "1" + "}" * 3000 + "\n",
        "big.yaml": "# " + "x" * (C.MAX_CONFIG_BYTES + 10) + "\n",
        "binary.yaml": "\xff\xfe\x00bad",
    }
    for name, text in cases.items():
        p = workdir / name
        p.write_bytes(text.encode("latin-1") if name == "binary.yaml" else text.encode())
        t0 = time.perf_counter()
        with pytest.raises(ConfigError):
            load_config(p)
        rc, out = _validate_file(p, capsys)
        assert rc == 2, name
        assert time.perf_counter() - t0 < 5.0, name
    assert "alias" in _validate_file(workdir / "laughs.yaml", capsys)[1].err
    assert "too long" in _validate_file(workdir / "scalar.yaml", capsys)[1].err
    assert "bytes" in _validate_file(workdir / "big.yaml", capsys)[1].err


@pytest.mark.parametrize("body,key", [
    ("colliders: [{type: plane, size: 10000}]\nliquid: {particle_radius: 0.0001}\n", "collider"),
    ("sources: [{type: box, lower: [0, 0, 0], upper: [100, 100, 100]}]\n", "source 'box'"),
    ("cloths: [{name: c, grid: {size: [1, 1], resolution: [4096, 4096]}}]\n", "cloths.0.grid.resolution"),
    ("cloths: [{name: c, grid: {size: [1000, 1000], resolution: [64, 64]}}]\nliquid: {particle_radius: 0.0001}\n",
     "cloth 'c'"),
    ("colliders: [{type: sphere, center: [0, 0, 0], radius: 1000}]\n", "collider 'collider'"),
    ("shot: {name: '..'}\n", "shot.name"),
    ("output: {dir: \"a\\0b\"}\n", "output.dir"),
    ("shot: {seed: 99999999999999999999}\n", "shot.seed"),
    ("colliders: [{type: plane, point: [0, .nan, 0]}]\n", "colliders.0.point.1"),
])
def test_runaway_scenes_refused_before_sampling(body, key, workdir, capsys):
    p = workdir / "big.yaml"
    p.write_text(body)
    t0 = time.perf_counter()
    rc, out = _validate_file(p, capsys)
    assert rc == 2 and key in out.err, out.err
    assert time.perf_counter() - t0 < 5.0
