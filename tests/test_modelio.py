"""The model file format (planshift.learning.modelio): the checksum covers the header too (issue 16).

On a small tree of arrays and values, so this module runs in well under a second; the slow
``test_learn_plan.py`` checks the same refusals on a learned model.
"""
from __future__ import annotations

import hashlib
import io
import json

import numpy as np
import pytest

from conftest import read_header, with_header
from planshift.errors import ModelFormatError
from planshift.learning import modelio


def small_tree() -> dict:
    return {
        "seed": 3,
        "settings": {"bin_width": 0.1, "hand_step": 0.02, "n_nodes": 9},
        "scene": {"name": "paper", "links": [0.8, 0.65]},
        "kin": {"coef": np.arange(6, dtype=float).reshape(2, 3), "labels": np.array(["a", "b"])},
        "stats": {"mode_keeping": {"explore2": {"fraction": 0.913}}, "pairs": (1, 2)},
    }


def v1_bytes(tree: dict) -> bytes:
    """A file as version 1 wrote it (the checksum over the arrays only), written independently."""
    meta, arrays = modelio.split(tree)
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        for part in (name.encode(), str(a.dtype).encode(), str(a.shape).encode(), a.tobytes()):
            h.update(part)
    header = {"format": "planshift-model", "version": 1, "sha256": h.hexdigest(), "tree": meta}
    buf = io.BytesIO()
    np.savez_compressed(buf, __meta__=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), **arrays)
    return buf.getvalue()


def test_round_trip():
    t = modelio.loads(modelio.dumps(small_tree()))
    assert t["settings"] == {"bin_width": 0.1, "hand_step": 0.02, "n_nodes": 9}
    assert np.array_equal(t["kin"]["coef"], small_tree()["kin"]["coef"])
    assert t["stats"]["pairs"] == [1, 2]
    assert read_header(modelio.dumps(small_tree()))["version"] == modelio.VERSION == 2


@pytest.mark.parametrize("edit", [
    lambda tr: tr["settings"].__setitem__("hand_step", 0.5),    # a setting
    lambda tr: tr.__setitem__("seed", 4),
    lambda tr: tr["scene"]["links"].__setitem__(0, 0.9),       # the scene
    lambda tr: tr["stats"]["mode_keeping"]["explore2"].__setitem__("fraction", 0.99),
    lambda tr: tr.__setitem__("extra", 1),                     # a value added
    lambda tr: tr["settings"].pop("n_nodes"),                 # a value removed
])
def test_a_header_edit_is_refused(edit):
    data = modelio.dumps(small_tree())
    header = read_header(data)
    edit(header["tree"])
    with pytest.raises(ModelFormatError, match="checksum"):
        modelio.loads(with_header(data, header))


def test_an_unedited_header_rewritten_still_loads():
    """The rewriting helper itself changes nothing a reader checks."""
    data = modelio.dumps(small_tree())
    assert modelio.loads(with_header(data, read_header(data)))["seed"] == 3


def test_version_1_files_still_load():
    t = modelio.loads(v1_bytes(small_tree()))
    assert t["settings"]["hand_step"] == 0.02 and t["kin"]["coef"].shape == (2, 3)


def test_a_version_2_file_relabelled_version_1_is_refused():
    """Downgrading the label does not skip the header check: the stored sum is not arrays-only."""
    data = modelio.dumps(small_tree())
    header = read_header(data)
    header["version"] = 1
    header["tree"]["settings"]["hand_step"] = 0.5
    with pytest.raises(ModelFormatError, match="checksum"):
        modelio.loads(with_header(data, header))


@pytest.mark.parametrize("version", [0, 3, "2", None, True])
def test_unknown_versions_are_refused(version):
    data = modelio.dumps(small_tree())
    header = read_header(data)
    header["version"] = version
    with pytest.raises(ModelFormatError, match="version"):
        modelio.loads(with_header(data, header))


def test_a_header_without_its_tree_is_refused():
    data = modelio.dumps(small_tree())
    header = read_header(data)
    del header["tree"]
    with pytest.raises(ModelFormatError, match="tree"):
        modelio.loads(with_header(data, header))


def test_an_array_edit_is_refused():
    tree = small_tree()
    data = modelio.dumps(tree)
    tree["kin"]["coef"][1, 2] += 1e-9
    _, arrays = modelio.split(tree)
    buf = io.BytesIO()
    np.savez_compressed(buf, __meta__=np.frombuffer(json.dumps(read_header(data)).encode(), dtype=np.uint8), **arrays)
    with pytest.raises(ModelFormatError, match="checksum"):
        modelio.loads(buf.getvalue())
