"""The whole state of an object graph as tensors and plain values, and back, to resume a run.

:func:`capture` walks an object (an agent with its networks, optimizers, replay or rollout
buffer, Lagrange multiplier, PID terms and random generators; a batched env's arrays) and
returns nested dicts and lists of tensors, numbers and strings only, which ``torch.save``
writes and ``torch.load(weights_only=True)`` reads back without running code from the file.
:func:`restore` writes such a capture back into an object of the same shape, built afresh
from the same config: networks and optimizers through their ``load_state_dict``, random
generators by their bit-generator state, everything else attribute by attribute.

What is not state is skipped: functions, classes, devices, dtypes, frozen configs (rebuilt from
the config) and anything else without plain data. Numpy arrays keep their dtype (as a tag
beside the tensor); numpy scalars and generators are tagged likewise.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from collections import Counter, defaultdict, deque
from typing import Any

import numpy as np
import torch
from torch import nn

_TAG = "__snapshot__"


def _tagged(kind: str, **fields: Any) -> dict[str, Any]:
    return {_TAG: kind, **fields}


SKIPPED = {_TAG: "skipped"}  # not state: the resumed object keeps its own


def _skip(obj: Any) -> bool:
    # Functions, methods, partials and classes are code, not state; a callable object (a
    # violation indicator with __call__) is walked like any other.
    if inspect.isroutine(obj) or isinstance(obj, (type, functools.partial)):
        return True
    if isinstance(obj, (torch.device, torch.dtype, np.dtype)):
        return True
    # A frozen dataclass is a config: the resumed object is built from the same one.
    params = getattr(type(obj), "__dataclass_params__", None)
    return bool(params is not None and params.frozen)


def capture(obj: Any, rows: int | None = None) -> Any:
    """``obj``'s state as tensors and plain values (see the module docstring).

    An object whose class names a ``SNAPSHOT_ROWS`` attribute (a replay buffer's ``size``)
    keeps only that many leading rows of its arrays: the rest is preallocated room."""
    if rows is not None and isinstance(obj, np.ndarray) and obj.ndim >= 1 \
            and obj.dtype != object:
        return {**capture(obj[:rows]), "rows": True}
    if isinstance(obj, dict) and rows is not None and all(isinstance(k, str) for k in obj):
        return _tagged("dict", keys=list(obj), values=[capture(v, rows) for v in obj.values()])
    if isinstance(obj, np.generic):  # first: np.float64 is also a float
        return _tagged("npscalar", dtype=str(obj.dtype), value=obj.item())
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().clone()
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            return _tagged("objarray", items=[capture(x) for x in obj.ravel()],
                           shape=list(obj.shape))
        return _tagged("ndarray", dtype=str(obj.dtype),
                       data=torch.from_numpy(np.ascontiguousarray(obj).copy().view(np.uint8)),
                       shape=list(obj.shape))
    if isinstance(obj, nn.Module):
        return _tagged("module", state=obj.state_dict())
    if isinstance(obj, torch.optim.Optimizer):
        return _tagged("optimizer", state=obj.state_dict())
    if isinstance(obj, np.random.Generator):
        return _tagged("generator", state=obj.bit_generator.state)
    if isinstance(obj, np.random.RandomState):
        name, keys, pos, has_gauss, gauss = obj.get_state()
        return _tagged("randomstate", name=name, keys=capture(keys), pos=pos,
                       has_gauss=has_gauss, gauss=gauss)
    if isinstance(obj, torch.Generator):
        return _tagged("torchgen", state=obj.get_state())
    if isinstance(obj, deque):
        return _tagged("deque", items=[capture(x) for x in obj], maxlen=obj.maxlen)
    if isinstance(obj, (list, tuple, set, frozenset)):
        kind = type(obj).__name__ if type(obj) in (list, tuple, set, frozenset) else "list"
        return _tagged(kind, items=[capture(x) for x in obj])
    if isinstance(obj, dict):
        if not all(isinstance(k, (str, int)) for k in obj):
            return SKIPPED  # keyed by objects: not state a resume can map back
        kind = ("counter" if isinstance(obj, Counter) else
                "defaultdict" if isinstance(obj, defaultdict) else "dict")
        return _tagged(kind, keys=list(obj), values=[capture(v) for v in obj.values()])
    if _skip(obj):
        return SKIPPED
    if hasattr(obj, "__dict__"):
        limit = getattr(type(obj), "SNAPSHOT_ROWS", None)
        n = int(getattr(obj, limit)) if limit else None
        fields = {k: capture(v, n) for k, v in vars(obj).items() if not _skip(v)}
        return _tagged("object", fields=fields)
    return SKIPPED


def _array(c: dict[str, Any]) -> np.ndarray:
    raw = c["data"].numpy()
    return raw.view(np.dtype(c["dtype"])).reshape(c["shape"]).copy()


def restore(target: Any, c: Any) -> Any:
    """The value ``c`` (a :func:`capture`) describes, written into ``target`` where it is an
    object, module, optimizer or generator of the same shape; returns what should stand in
    ``target``'s place."""
    if not isinstance(c, dict) or _TAG not in c:
        if isinstance(c, torch.Tensor) and isinstance(target, torch.Tensor):
            if target.shape == c.shape and target.dtype == c.dtype:
                with torch.no_grad():  # in place: views of it (numpy's, a module's) stay
                    target.copy_(c)
                return target
            return c.to(target.device)
        return c
    kind = c[_TAG]
    if kind == "skipped":
        return target
    if kind == "ndarray":
        value = _array(c)
        if isinstance(target, np.ndarray) and target.dtype == value.dtype \
                and target.flags.writeable and (target.shape == value.shape or (
                    c.get("rows") and target.shape[1:] == value.shape[1:]
                    and len(target) >= len(value))):
            # In place: a tensor made from it still sees it.
            if target.shape == value.shape:
                target[...] = value
            else:
                target[:len(value)] = value
            return target
        return value
    if kind == "objarray":
        items = [restore(None, x) for x in c["items"]]
        out = np.empty(len(items), dtype=object)
        out[:] = items
        return out.reshape(c["shape"])
    if kind == "npscalar":
        return np.dtype(c["dtype"]).type(c["value"])
    if kind == "module":
        target.load_state_dict(c["state"])
        return target
    if kind == "optimizer":
        target.load_state_dict(c["state"])
        return target
    if kind == "generator":
        target = target if isinstance(target, np.random.Generator) else np.random.default_rng()
        target.bit_generator.state = c["state"]
        return target
    if kind == "randomstate":
        target = target if isinstance(target, np.random.RandomState) else np.random.RandomState()
        target.set_state((c["name"], restore(None, c["keys"]), c["pos"], c["has_gauss"],
                          c["gauss"]))
        return target
    if kind == "torchgen":
        target = target if isinstance(target, torch.Generator) else torch.Generator()
        target.set_state(c["state"])
        return target
    if kind in ("list", "tuple", "set", "frozenset", "deque"):
        old = list(target) if isinstance(target, (list, tuple, deque)) else []
        items = [restore(old[i] if i < len(old) else None, x) for i, x in enumerate(c["items"])]
        if kind == "deque":
            return deque(items, maxlen=c["maxlen"])
        return {"list": list, "tuple": tuple, "set": set, "frozenset": frozenset}[kind](items)
    if kind in ("dict", "counter", "defaultdict"):
        old = target if isinstance(target, dict) else {}
        values = {k: restore(old.get(k), v) for k, v in zip(c["keys"], c["values"], strict=True)}
        if kind == "counter":
            return Counter(values)
        if kind == "defaultdict" and isinstance(target, defaultdict):
            out = defaultdict(target.default_factory)
            out.update(values)
            return out
        return values
    if kind == "object":
        if target is None:
            raise ValueError("a snapshot holds an object where the resumed one has none")
        for key, value in c["fields"].items():
            current = getattr(target, key, None)
            new = restore(current, value)
            if new is not current:
                if dataclasses.is_dataclass(target):
                    object.__setattr__(target, key, new)
                else:
                    setattr(target, key, new)
        return target
    raise ValueError(f"unknown snapshot entry {kind!r}")


__all__ = ["capture", "restore"]
