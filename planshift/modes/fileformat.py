"""ModeDiscovery in the model file: named plain arrays, no pickle (format version 1).

The model file (:mod:`planshift.learning.modelio`) stores each component as
npz arrays.  Every part of the discovery writes and reads its own arrays —
the step records, the motion test, the groups, the labels — and this module
fixes the rest: the header (format version, kind, parameters, noise σ) and the
names and order of all arrays.  A name never changes, so that model files
written before still load.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from planshift.errors import ModelFormatError

FORMAT_VERSION = 1
PARAMS = ("threshold_factor", "floor", "persistence_factor", "persist_steps", "min_events", "warmup",
          "dependence_tol", "push_fraction", "support_factor", "confidence", "min_mode_count",
          "pool_noise")
_INT_PARAMS = ("min_events", "warmup", "min_mode_count", "persist_steps")
# every array of a ModeDiscovery, in the order it is written
FILE_KEYS = ("format_version", "kind", "params", "noise",                         # header
             "Y", "Yp", "M", "C", "ep", "step", "key", "lab", "step_modes",         # records
             "counters", "prev_y", "has_prev",                                       # stream state
             "rest_len", "rest_flat", "rest_b", "fresh", "pending_conf", "pending_conf_mean",
             "pending_conf_rest", "n_conf",                                          # motion test
             "var_group", "pusher",                                                  # groups
             "mode_keys",                                                            # labels
             "TH", "THp", "prev_theta")                                              # θ, once given


def header(estimator: Any, noise: np.ndarray) -> dict[str, np.ndarray]:
    """The header arrays: format version, kind, the parameters of ``estimator`` and σ."""
    return {"format_version": np.array(FORMAT_VERSION), "kind": np.array("ModeDiscovery"),
            "params": np.array([float(getattr(estimator, p)) for p in PARAMS]),
            "noise": noise.copy()}


def in_file_order(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``arrays`` ordered as :data:`FILE_KEYS` (the order of the model file's header)."""
    return {k: arrays[k] for k in FILE_KEYS if k in arrays}


def read_header(arrays: Mapping[str, np.ndarray]) -> tuple[dict[str, Any], np.ndarray]:
    """The constructor keywords and σ stored by :func:`header`.

    Raises
    ------
    ModelFormatError : another kind or format version, or the wrong number of parameters.
    KeyError, ValueError, TypeError : a header array is missing or malformed.
    """
    if int(np.asarray(arrays["format_version"])) != FORMAT_VERSION or \
            str(np.asarray(arrays["kind"])) != "ModeDiscovery":
        raise ModelFormatError("not a ModeDiscovery of format version 1")
    p = np.asarray(arrays["params"], float)
    if p.shape != (len(PARAMS),):
        raise ModelFormatError("ModeDiscovery params have the wrong length")
    kw = dict(zip(PARAMS, p.tolist()))
    for name in _INT_PARAMS:
        kw[name] = int(kw[name])
    kw["pool_noise"] = bool(kw["pool_noise"])
    return kw, np.asarray(arrays["noise"], float)
