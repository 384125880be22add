"""The abstract model's state domain with numpy alone: each state field's unit and allowed range, and the one check
that names the offending field. ``model.initial.check_state``, the deployment ``Policy`` and ``eval.py --states`` use it.

    check_fields({"c1": 0, "theta1": 0.1, "dtheta1": 2.0, "r1": 0.18}, n_parts=9, where="Policy: ")

A wrong type raises ``InputTypeError``, a value outside the domain (or not finite) ``InputError``; both are
``InputError``, a ``ValueError``.
"""

from __future__ import annotations

import math

import numpy as np


class InputError(ValueError):
    """An input outside its allowed domain: the message names the field, the allowed range and the first bad value."""


class InputTypeError(InputError, TypeError):
    """An input of the wrong type (a string, an object, a bool where a part index is expected)."""


FLOAT_RANGES = {
    "theta1": ((-np.pi / 2, np.pi / 2, True, True), "[-pi/2, pi/2] rad (the rod above the ground)"),
    "dtheta1": ((-1e3, 1e3, False, False), "(-1000, 1000) rad/s"),
    "r1": ((0.0, 10.0, False, False), "(0, 10) m"),
    "dr1": ((-1e3, 1e3, False, False), "(-1000, 1000) m/s"),
    "t": ((0.0, math.inf, True, False), "[0, inf) s"),
}
"""The continuous fields of a state: ((lo, hi, lo included, hi included), the allowed range in words); every value
must also be finite. c1 is checked apart."""


def in_range(v, bounds):
    """Whether ``v`` (a float or an array) lies in ``bounds`` = (lo, hi, lo included, hi included)."""
    lo, hi, lo_in, hi_in = bounds
    return ((v >= lo) if lo_in else (v > lo)) & ((v <= hi) if hi_in else (v < hi))


def check_fields(fields: dict, n_parts: int, where: str = "", parts: list[str] | None = None) -> dict[str, np.ndarray]:
    """Check the state fields in ``fields`` (any of c1 and ``FLOAT_RANGES``' names, scalars or arrays) and return them
    as numpy arrays (c1 int64, the others float64, unbroadcast).

    c1 must be an integer part index in [0, n_parts) (an integral float is taken; a bool, 1.7 or -1 are not), every
    other field finite and in its range, and all shapes must broadcast together. The first violation raises one
    ``InputError`` (``InputTypeError`` for a wrong type) whose message starts with ``where`` and names the field, the
    allowed range, the first bad value and its index, and how many entries are bad. ``parts`` (names) are listed in
    c1's message.
    """
    fast = check_scalars(fields, n_parts)  # one state as Python numbers (a robot's query)
    if fast is not None:
        return {name: np.asarray(v, np.int64 if name == "c1" else np.float64) for name, v in fast.items()}
    c1_allowed = lambda: (
        f"an integer part index in [0, {n_parts})" + (f" ({', '.join(f'{i} {p}' for i, p in enumerate(parts))})" if parts else "")
    )
    out = {name: real_array(value, name, where, c1_allowed if name == "c1" else None) for name, value in fields.items()}
    try:
        np.broadcast_shapes(*(v.shape for v in out.values()))
    except ValueError:
        shapes = ", ".join(f"{k} {v.shape}" for k, v in out.items())
        raise InputError(f"{where}the fields must broadcast to one batch shape; got shapes {shapes}") from None
    for name, v in out.items():
        if name == "c1":
            if v.dtype.kind == "f":
                finite = np.isfinite(v)
                z = np.where(finite, v, 0)
                bad = ~finite | (z != np.round(z))
            else:
                z, bad = v, False
            bad = bad | (z < 0) | (z >= n_parts)
            if bad.any():
                raise_first_bad(bad, v, name, c1_allowed(), where, "be")
            out[name] = v.astype(np.int64)
        else:
            bounds, allowed = FLOAT_RANGES[name]
            v = v.astype(np.float64)
            good = np.isfinite(v) & in_range(v, bounds)
            if not good.all():
                raise_first_bad(~good, v, name, allowed, where, "be finite and in")
            out[name] = v
    return out


def check_scalars(fields: dict, n_parts: int) -> dict | None:
    """``check_fields`` of one state given as Python ints and floats, without numpy's per-call cost: the fields as
    Python numbers (c1 an int), or None if any is not a Python number or is bad (``check_fields`` then raises)."""
    out = {}
    for name, v in fields.items():
        if type(v) is not float and type(v) is not int:
            return None
        if name == "c1":
            if type(v) is float and not (math.isfinite(v) and v == round(v)):
                return None
            if not 0 <= v < n_parts:
                return None
            out[name] = int(v)
        else:
            if not (math.isfinite(v) and in_range(v, FLOAT_RANGES[name][0])):
                return None
            out[name] = float(v)
    return out


def real_array(value, name: str, where: str = "", allowed=None) -> np.ndarray:
    """``value`` as a numpy array of real numbers (ints or floats; not bools, strings or objects), or
    ``InputTypeError`` naming ``name`` and what it must be (``allowed()``, default: a real number or an array)."""
    must = allowed() if allowed else "a real number or an array of them"
    try:
        v = np.asarray(value)
    except ValueError as e:  # ragged nested sequences
        raise InputTypeError(f"{where}{name} must be {must}; got a ragged {type(value).__name__} ({e})") from None
    if v.dtype.kind not in "iuf":
        what = "a bool" if v.dtype.kind == "b" else f"{type(value).__name__} of dtype {v.dtype}"
        raise InputTypeError(f"{where}{name} must be {must}; got {what}: {_short(value)}")
    return v


def raise_first_bad(bad: np.ndarray, v: np.ndarray, name: str, allowed: str, where: str = "", must: str = "be") -> None:
    """Raise ``InputError``: ``{where}{name} must {must} {allowed}; got <first bad value> at index <i> (<n> of <N>)``."""
    idx = tuple(int(i) for i in np.argwhere(bad)[0]) if v.ndim else ()
    at = f" at index {idx} ({int(np.sum(bad))} of {np.size(bad)} entries)" if v.ndim else ""
    raise InputError(f"{where}{name} must {must} {allowed}; got {v[idx].item()!r}{at}")


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
