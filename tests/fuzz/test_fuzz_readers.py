"""Fuzz every reader and the weights loader: generated bad input gives a clean one-line InputError or a
checked result (finite, bounded), never another exception. Deterministic (derandomize=True, no example
database) with a fixed example budget, so CI stays fast: EXAMPLES[reader] generated inputs per reader.

A failure here prints the shrunk input (the edit operations applied to the reader's seed file); add it to
test_bad_inputs.py as a regression case when it is fixed.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import fuzz_support as F

pytestmark = pytest.mark.slow  # ~30 s of generated inputs: the full suite (CI) runs it, the fast lane does not

# generated examples per reader (the README's reliability table quotes these)
EXAMPLES = {"tracking csv": 320, "tracking long csv": 300, "tracking jsonl": 320, "tracking json array": 300,
            "tracking bvh": 300, "motion bvh": 300, "amass npz": (200, 120), "joint map": (180, 120),
            "weights": (180, 120)}


SCALE = float(os.environ.get("MMD_FUZZ_SCALE", "1"))  # the probe (probe.py) runs more; CI runs EXAMPLES


def _settings(n: int):
    return settings(max_examples=max(1, int(n * SCALE)), derandomize=True, deadline=None, database=None, print_blob=False,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


value = st.one_of(st.sampled_from(F.NASTY), st.floats(allow_nan=True, allow_infinity=True).map(repr),
                  st.integers(-10 ** 30, 10 ** 30).map(str), st.text(max_size=8))
frac = st.floats(0, 1)
text_op = st.one_of(
    st.tuples(st.just("num"), frac, value),
    st.tuples(st.just("num"), frac, value),  # twice as likely: the values are where readers go wrong
    st.tuples(st.just("del_line"), frac),
    st.tuples(st.just("dup_line"), frac, st.integers(1, 3)),
    st.tuples(st.just("swap"), frac, frac),
    st.tuples(st.just("truncate"), frac),
    st.tuples(st.just("insert"), frac, st.one_of(value, st.text(max_size=16))),
    st.tuples(st.just("line"), frac, st.one_of(value, st.text(max_size=40))),
)
text_ops = st.lists(text_op, min_size=1, max_size=4)
byte_op = st.one_of(st.tuples(st.just("truncate"), frac), st.tuples(st.just("flip"), frac, st.integers(0, 255)),
                    st.tuples(st.just("insert"), frac, st.binary(min_size=1, max_size=16)))
byte_ops = st.lists(byte_op, min_size=1, max_size=3)

_SEEDS: dict[str, str] = {}


def _seed_text(reader: str) -> str:
    if reader not in _SEEDS:
        _SEEDS[reader] = F.READERS[reader].seed().decode("utf-8")
    return _SEEDS[reader]


def _run_text(reader: str, work: Path, ops) -> None:
    r = F.READERS[reader]
    path = work / f"{reader.replace(' ', '_')}{r.suffix}"
    path.write_bytes(F.mutate_text(_seed_text(reader), ops).encode("utf-8", "surrogatepass"))
    F.outcome(r.load, path, reader)


def _text_test(reader: str):
    @_settings(EXAMPLES[reader])
    @given(ops=text_ops)
    def test(work, ops):
        _run_text(reader, work, ops)

    test.__name__ = f"test_fuzz_{reader.replace(' ', '_')}"
    test.__doc__ = f"{reader}: {EXAMPLES[reader]} mutated seed files, each one clean error or a checked result"
    return test


test_fuzz_tracking_csv = _text_test("tracking csv")
test_fuzz_tracking_long_csv = _text_test("tracking long csv")
test_fuzz_tracking_jsonl = _text_test("tracking jsonl")
test_fuzz_tracking_json_array = _text_test("tracking json array")
test_fuzz_tracking_bvh = _text_test("tracking bvh")
test_fuzz_motion_bvh = _text_test("motion bvh")


# --------------------------------------------------------------------------------------------------
# AMASS .npz: the fields (dtype, shape, values) and the archive bytes

_SHAPES = [(), (1,), (0,), (0, 16), (12,), (16,), (12, 3), (13, 3), (12, 156), (12, 72), (12, 165), (12, 100),
           (0, 156), (1, 156), (2, 2, 2), (12, 1)]
_DTYPES = [np.float64, np.float32, np.float16, np.int64, np.uint8, np.bool_, np.complex64]
field_array = st.one_of(
    st.tuples(st.sampled_from(_DTYPES), st.sampled_from(_SHAPES)).flatmap(
        lambda ds: hnp.arrays(ds[0], ds[1], elements=None if ds[0] in (np.bool_,) else
                              hnp.from_dtype(np.dtype(ds[0]), allow_nan=True, allow_infinity=True))),
    st.sampled_from([np.array("male"), np.array("robot"), np.array(b"female"), np.array(["a", "b"]),
                     np.array(1e-4), np.array(1e9), np.array(0.0), np.array(30.0), np.array(1e300),
                     np.full((12, 156), 1e300), np.zeros((0, 16)), np.array([], dtype=np.float64)]))
amass_op = st.one_of(
    st.tuples(st.just("drop"), st.sampled_from(sorted(F.seed_amass_fields()))),
    st.tuples(st.just("set"), st.sampled_from(sorted(F.seed_amass_fields()) + ["mocap_frame_rate"]), field_array),
    st.tuples(st.just("value"), st.sampled_from(["poses", "trans", "betas"]), frac,
              st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e155, 1e9, 0.0])),
)


@_settings(EXAMPLES["amass npz"][0])
@given(ops=st.lists(amass_op, min_size=1, max_size=3), compressed=st.booleans())
def test_fuzz_amass_fields(work, ops, compressed):
    fields = F.seed_amass_fields()
    for op in ops:
        if op[0] == "drop":
            fields.pop(op[1], None)
        elif op[0] == "set":
            fields[op[1]] = op[2]
        elif op[1] in fields and fields[op[1]].size and fields[op[1]].dtype.kind in "fiub":
            a = np.array(fields[op[1]], dtype=np.float64)
            a.reshape(-1)[F._at(op[2], a.size)] = op[3]
            fields[op[1]] = a
    path = work / "fields.npz"
    path.write_bytes(F.npz_bytes(fields, compressed))
    F.outcome(F.load_motion, path, "amass npz")


@_settings(EXAMPLES["amass npz"][1])
@given(ops=byte_ops, compressed=st.booleans())
def test_fuzz_amass_bytes(work, ops, compressed):
    path = work / "bytes.npz"
    path.write_bytes(F.mutate_bytes(F.npz_bytes(F.seed_amass_fields(), compressed), ops))
    F.outcome(F.load_motion, path, "amass npz")


# --------------------------------------------------------------------------------------------------
# joint maps: any JSON, any bytes

json_value = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers() | st.text(max_size=12),
                          lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=12), kids,
                                                                                      max_size=4), max_leaves=12)
smpl_names = st.sampled_from(["pelvis", "left_hip", "spine1", "head", "left_wrist", "neck", "jaw", "Pelvis", ""])


@_settings(EXAMPLES["joint map"][0])
@given(doc=st.one_of(json_value, st.dictionaries(smpl_names, st.one_of(st.text(max_size=12), json_value), max_size=6)),
       encoding=st.sampled_from(["utf-8", "utf-8-sig", "utf-16", "latin-1"]))
def test_fuzz_joint_map_json(work, doc, encoding):
    path = work / "map.json"
    path.write_bytes(json.dumps(doc, ensure_ascii=False).encode(encoding, "replace"))
    F.outcome(F.load_joint_map, path, "joint map")


@_settings(EXAMPLES["joint map"][1])
@given(ops=text_ops)
def test_fuzz_joint_map_text(work, ops):
    path = work / "map_text.json"
    path.write_bytes(F.mutate_text(F.seed_joint_map().decode(), ops).encode("utf-8", "surrogatepass"))
    F.outcome(F.load_joint_map, path, "joint map")


# --------------------------------------------------------------------------------------------------
# weights: the metadata, the tensors, the file bytes

_PARTS: dict[str, tuple] = {}


def _parts():
    if "seed" not in _PARTS:
        _PARTS["seed"] = F.weights_parts()
    tensors, info = _PARTS["seed"]
    return {k: v.clone() for k, v in tensors.items()}, json.loads(json.dumps(info))


config_keys = st.sampled_from(["latent", "window", "blocks", "d_state", "expand", "d_conv", "mlp_layers", "steps",
                               "arch", "bidirectional", "fused", "scan_path"])
weights_op = st.one_of(
    st.tuples(st.just("config"), config_keys, json_value),
    st.tuples(st.just("config_del"), config_keys),
    st.tuples(st.just("info"), st.sampled_from(["config", "meta"]), json_value),
    st.tuples(st.just("raw"), st.one_of(st.text(max_size=30), st.just("[" * 50_000))),
    st.tuples(st.just("tensor"), frac, st.sampled_from(["nan", "inf", "int", "shape", "drop", "zero", "huge",
                                                        "half", "extra"])),
    st.tuples(st.just("norm"), st.sampled_from(["norm.mean", "norm.std"]),
              st.sampled_from(["nan", "zero", "negative", "short", "int", "drop", "2d"])),
)


@_settings(EXAMPLES["weights"][0])
@given(ops=st.lists(weights_op, min_size=1, max_size=3))
def test_fuzz_weights_contents(work, ops):
    tensors, info = _parts()
    raw = None
    names = sorted(k for k in tensors if not k.startswith("norm."))
    for op in ops:
        if op[0] == "config" and isinstance(info.get("config"), dict):
            info["config"][op[1]] = op[2]
        elif op[0] == "config_del" and isinstance(info.get("config"), dict):
            info["config"].pop(op[1], None)
        elif op[0] == "info":
            info[op[1]] = op[2]
        elif op[0] == "raw":
            raw = op[1]
        elif op[0] == "tensor":
            k = names[F._at(op[1], len(names))]
            if k not in tensors:
                continue
            t, how = tensors[k], op[2]
            if how == "nan":
                t = t.clone().double().reshape(-1)
                t[0] = float("nan")
                t = t.reshape(tensors[k].shape)
            elif how == "inf":
                t = torch.full(t.shape, float("inf"))
            elif how == "int":
                t = t.to(torch.int64)
            elif how == "shape":
                t = torch.zeros(t.numel() + 1)
            elif how == "drop":
                del tensors[k]
                continue
            elif how == "zero":
                t = torch.zeros_like(t)
            elif how == "huge":
                t = torch.full(t.shape, 1e30)
            elif how == "half":
                t = t.half() if t.is_floating_point() else t
            elif how == "extra":
                tensors["extra.weight"] = torch.zeros(3)
            tensors[k] = t.contiguous()
        elif op[0] == "norm":
            k, how = op[1], op[2]
            t = {"nan": torch.full((132,), float("nan")), "zero": torch.zeros(132), "negative": -torch.ones(132),
                 "short": torch.ones(66), "int": torch.ones(132, dtype=torch.int32), "2d": torch.ones(2, 132)}.get(how)
            if t is None:
                tensors.pop(k, None)
            else:
                tensors[k] = t
    path = work / "w.safetensors"
    F.write_weights(path, tensors, info, raw)
    F.outcome(F.load_weights, path, "weights")


_WEIGHT_BYTES: dict[str, bytes] = {}


@_settings(EXAMPLES["weights"][1])
@given(ops=byte_ops)
def test_fuzz_weights_bytes(work, ops):
    if "seed" not in _WEIGHT_BYTES:
        tensors, info = _parts()
        F.write_weights(work / "seed.safetensors", tensors, info)
        _WEIGHT_BYTES["seed"] = (work / "seed.safetensors").read_bytes()
    path = work / "wb.safetensors"
    path.write_bytes(F.mutate_bytes(_WEIGHT_BYTES["seed"], ops))
    F.outcome(F.load_weights, path, "weights")


def test_budget_meets_the_issue():
    """>= 300 generated inputs per reader in total (the README quotes EXAMPLES)."""
    totals = {k: sum(v) if isinstance(v, tuple) else v for k, v in EXAMPLES.items()}
    assert min(totals.values()) >= 300, totals
