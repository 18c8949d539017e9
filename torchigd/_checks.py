"""Input validation at the Python boundary: every public entry point checks
its arguments here, once, and raises ValueError/TypeError naming the argument,
so nothing malformed reaches the C++ code."""
from __future__ import annotations

import numbers

import numpy as np
import torch


# Largest coordinate accepted: beyond it float32 tracing cannot tell points apart.
MAX_COORD = 1e15
# Largest intensity/albedo accepted: keeps every intermediate finite in float64.
MAX_RADIOMETRIC = 1e30
MAX_IMAGE_SIDE = 16384
MAX_SPP = 1 << 20


def to_numpy(value, name: str) -> np.ndarray:
    """A numpy view of an array-like (numpy, torch, list); TypeError otherwise."""
    if isinstance(value, torch.Tensor):
        if value.device.type == "meta":
            raise ValueError(f"{name}: a meta tensor has no values")
        t = value.detach().cpu()
        if t.dtype in (torch.bfloat16, torch.float16):
            t = t.float()  # numpy has no bfloat16
        return t.numpy()
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, (list, tuple, numbers.Number)):
        try:
            return np.asarray(value)
        except Exception as exc:  # ragged lists
            raise TypeError(f"{name}: expected an array of numbers, got {value!r}") from exc
    raise TypeError(f"{name}: expected a numpy array, torch tensor or sequence, got {type(value).__name__}")


def float_array(value, name: str, shape: tuple | None = None) -> np.ndarray:
    """A finite float64 array of the given shape (None entries match any size)."""
    arr = to_numpy(value, name)
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name}: expected real numbers, got dtype {arr.dtype}")
    arr = np.asarray(arr, dtype=np.float64)
    if shape is not None:
        check_shape(arr.shape, shape, name)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return arr


def check_shape(actual: tuple, expected: tuple, name: str) -> None:
    ok = len(actual) == len(expected) and all(e is None or a == e for a, e in zip(actual, expected))
    if not ok:
        pretty = "(" + ", ".join("N" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name}: expected shape {pretty}, got {tuple(actual)}")


def vec3(value, name: str) -> np.ndarray:
    return float_array(value, name, (3,))


def rgb(value, name: str, *, nonnegative: bool = True) -> np.ndarray:
    """A scalar (grey) or 3 values, finite (and >= 0 unless told otherwise)."""
    arr = float_array(value, name)
    if arr.shape == ():
        arr = np.full(3, float(arr))
    elif arr.shape != (3,):
        raise ValueError(f"{name}: expected a scalar or 3 values (RGB), got shape {arr.shape}")
    if nonnegative and np.any(arr < 0):
        raise ValueError(f"{name}: must be non-negative, got {arr.tolist()}")
    return arr


def real_number(value, name: str) -> float:
    """A real Python/numpy number (not a bool) as a float."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a number, got {value!r}")
    return float(value)


def positive_int(value, name: str, maximum: int | None = None) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral, np.integer)):
        raise TypeError(f"{name}: expected a positive integer, got {value!r}")
    if value <= 0:
        raise ValueError(f"{name}: expected a positive integer, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name}: at most {maximum} is supported, got {value}")
    return int(value)


def non_negative_float(value, name: str, maximum: float) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a non-negative number, got {value!r}")
    value = float(value)
    if not (0 <= value <= maximum):
        raise ValueError(f"{name}: expected a number in [0, {maximum}], got {value}")
    return value


def bounded(value, name: str, limit: float):
    """Raises ValueError when |value| exceeds `limit` anywhere (numpy or torch)."""
    if isinstance(value, torch.Tensor):
        arr = value.detach().abs().max().item() if value.numel() else 0.0
    else:
        arr = float(np.abs(value).max()) if np.size(value) else 0.0
    if arr > limit:
        raise ValueError(f"{name}: magnitude {arr:.3g} exceeds {limit:.0e}, beyond what the renderer represents")
    return value


def finite_tensor(value, name: str) -> torch.Tensor:
    """A floating torch tensor (numbers and arrays are converted), finite."""
    if not isinstance(value, torch.Tensor):
        value = torch.as_tensor(float_array(value, name))
    if value.device.type == "meta":
        raise ValueError(f"{name}: a meta tensor has no values")
    if not (value.is_floating_point()):
        if value.dtype == torch.bool or value.is_complex():
            raise TypeError(f"{name}: expected a real floating tensor, got {value.dtype}")
        value = value.to(torch.get_default_dtype())
    if not bool(torch.isfinite(value.detach()).all()):
        raise ValueError(f"{name}: contains NaN or Inf")
    return value
