"""Compiled kernels (numba): one decorator, one registry, one :func:`compile_all`.

A kernel lives in the module of the mechanism it serves (the triangle sweeps in
:mod:`sim.solids`, the wind's pass in :mod:`sim.wind`, the pair list's loops in
:mod:`sim.search`); this module only compiles them. Each kernel is compiled for exactly one
signature of arrays of any layout, so the water's column-major arrays, the mist's row-major
ones and views of either run the same machine code, and a fresh install compiles each kernel
once. Compiled code is cached on disk (``cache=True``): only the first run after an install
compiles; later ones load.
"""

from __future__ import annotations

import functools
import importlib
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import numba
from numba import boolean, float64, int64, void
from numba.types import UniTuple  # type: ignore[attr-defined]

#: Argument types: arrays of any layout (C, Fortran or strided views) of one and two axes.
F1, F2 = float64[:], float64[:, :]
I1, I2 = int64[:], int64[:, :]
B1 = boolean[:]

__all__ = ["B1", "F1", "F2", "I1", "I2", "KERNELS", "Kernel", "UniTuple", "boolean", "compile_all", "float64",
           "helper", "int64", "kernel", "void"]  # fmt: skip

#: The modules that define kernels, in the order a run first needs them (what
#: :func:`compile_all` imports, so that its registry is complete).
MODULES = (
    "sim.vec",
    "sim.wind",
    "sim.motion",
    "sim.waves",
    "sim.solids",
    "sim.search",
    "sim.pairs",
    "sim.mist",
    "sim.streams",
)

_compiling = threading.Lock()

#: Every kernel by name, in the order their modules define them.
KERNELS: dict[str, Kernel] = {}


class Kernel:
    """A compiled function of one signature: compiled (or loaded from the disk cache) on its
    first call or its :meth:`compile`, and never again. Other argument types are converted to
    the signature's (C or Fortran arrays to any-layout ones, ints to floats) rather than
    compiled for; a type that cannot be converted is a TypeError, not a silent compile."""

    def __init__(self, function: Callable, signature: Any, ahead: bool = True) -> None:
        self.name = function.__name__
        self.signature = signature
        self.ahead = ahead
        self.dispatcher = numba.njit(cache=True, nogil=True)(function)
        self._compiled = threading.Event()
        functools.update_wrapper(self, function)

    def compile(self) -> bool:
        """Compile or load the kernel now (once); True if it was compiled, False if it was
        loaded from the disk cache or was ready already."""
        with _compiling:  # a background list build may make the first call too
            if self._compiled.is_set():
                return False
            self.dispatcher.compile(self.signature)
            self.dispatcher.disable_compile()
            self._compiled.set()
        return bool(self.dispatcher.stats.cache_misses)

    def __call__(self, *args):
        if not self._compiled.is_set():
            self.compile()
        return self.dispatcher(*args)


def kernel(signature, ahead: bool = True) -> Callable[[Callable], Kernel]:
    """``numba.njit`` (cached, releasing the GIL) for exactly one ``signature``; registered in
    :data:`KERNELS`. ``ahead=False`` leaves a kernel that only some scenes use (moving solids,
    large meshes) out of :func:`compile_all`: it compiles on its first call, so a fresh
    install's first run of any other scene does not wait for it."""

    def wrap(function: Callable) -> Kernel:
        compiled = Kernel(function, signature, ahead)
        KERNELS[compiled.name] = compiled
        return compiled

    return wrap


Function = TypeVar("Function", bound=Callable[..., Any])


def helper(function: Function) -> Function:
    """A helper of kernels (inlined into them): compiled with its callers."""
    return numba.njit(cache=True, nogil=True, inline="always")(function)  # type: ignore[return-value]


def compile_all(reverse: bool = False) -> list[str]:
    """Compile or load every kernel of :data:`MODULES` that is compiled ahead (all but those
    declared ``ahead=False``), in their order (``reverse``: from the last; a second process
    compiling from the other end meets this one half way, each loading what the other has put
    in the disk cache). Returns the names compiled here (not loaded from the cache)."""
    for module in MODULES:
        importlib.import_module(module)
    kernels = [k for k in KERNELS.values() if k.ahead]
    return [k.name for k in (reversed(kernels) if reverse else kernels) if k.compile()]
