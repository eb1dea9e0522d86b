"""Memory held by a prepared estimator: the bytes of the arrays and buffers it references."""

from __future__ import annotations

import sys
import types
from collections import deque
from dataclasses import fields, is_dataclass

import numpy as np

_SKIP = (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType,
         types.MethodType, str, int, float, bool, complex, type(None))


def _root_array(a: np.ndarray) -> np.ndarray:
    """The array that owns `a`'s memory (a view's base chain, numpy arrays only)."""
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


def deep_nbytes(obj: object, max_nodes: int = 200_000) -> int:
    """Bytes of every numpy array (counted once per owning buffer), bytes object and
    bytearray reachable from `obj` through attributes, dataclass fields, mappings and
    sequences; other objects add their `sys.getsizeof`.  Stops after `max_nodes` objects."""
    seen: set[int] = set()
    total = 0
    todo: deque = deque([obj])
    nodes = 0
    while todo and nodes < max_nodes:
        o = todo.popleft()
        if isinstance(o, _SKIP) or id(o) in seen:
            continue
        seen.add(id(o))
        nodes += 1
        if isinstance(o, np.ndarray):
            root = _root_array(o)
            if root is not o:
                if id(root) in seen:
                    continue
                seen.add(id(root))
            total += root.nbytes
            if root.dtype == object:
                todo.extend(root.ravel().tolist())
            continue
        if isinstance(o, (bytes, bytearray, memoryview)):
            total += o.nbytes if isinstance(o, memoryview) else len(o)
            continue
        total += sys.getsizeof(o, 0)
        if isinstance(o, dict):
            todo.extend(o.keys())
            todo.extend(o.values())
        elif isinstance(o, (list, tuple, set, frozenset, deque)):
            todo.extend(o)
        else:
            if is_dataclass(o):
                todo.extend(getattr(o, f.name, None) for f in fields(o))
            d = getattr(o, "__dict__", None)
            if isinstance(d, dict):
                todo.extend(d.values())
            for name in getattr(type(o), "__slots__", ()):
                todo.append(getattr(o, name, None))
    return total
