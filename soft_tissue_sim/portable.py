"""Transcendental functions that give the same bits on every x86-64 processor.

numpy evaluates ``cbrt``, ``exp``, ``arctan2`` and their kin with vector code chosen at run time:
on an AVX-512 processor (Intel Xeon) with its own or SVML routines, elsewhere (AMD EPYC) with the C
library's, and the two differ in the last bits. A model built through them gets another hash on
another processor. These versions call the C library element by element (Python's ``math``), as
slow as a Python loop, for the builder's arrays of at most a few hundred thousand values.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import ndimage


def _elementwise(function, *arrays: np.ndarray) -> np.ndarray:
    arrays = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in arrays))
    flat = [a.ravel().tolist() for a in arrays]
    return np.fromiter(map(function, *flat), np.float64, count=arrays[0].size) \
        .reshape(arrays[0].shape)


def cbrt(values: np.ndarray) -> np.ndarray:
    """Cube root, float64 of the shape of ``values``."""
    return _elementwise(math.cbrt, values)


def exp(values: np.ndarray) -> np.ndarray:
    """e ** values, float64 of the shape of ``values``."""
    return _elementwise(math.exp, values)


def arctan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Angle of (x, y) in radians, -pi..pi, float64 of the broadcast shape."""
    return _elementwise(math.atan2, y, x)


def gaussian_filter(data: np.ndarray, sigma: float, output: np.ndarray | None = None,
                    truncate: float = 4.0) -> np.ndarray:
    """``scipy.ndimage.gaussian_filter(data, sigma, output=output, truncate=truncate)`` (mode
    'reflect', every axis) with the kernel's weights from :func:`exp`.

    data : (I, J, K) array; sigma : voxels; returns : the filtered array (``output`` if given)
    """
    radius = int(truncate * sigma + 0.5)
    offsets = np.arange(-radius, radius + 1, dtype=np.float64)
    weights = exp(-0.5 / (sigma * sigma) * offsets ** 2)
    weights /= weights.sum()
    source = data
    if output is None:
        output = np.empty_like(data)
    for axis in range(data.ndim):
        ndimage.correlate1d(source, weights, axis, output, mode='reflect')
        source = output
    return output
