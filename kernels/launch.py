"""Kernel launches with the arguments named by the kernel's own parameters.

``wp.launch`` matches its ``inputs`` and ``outputs`` lists to a kernel's parameters by
position and checks their types, not their meanings: two arrays of one dtype in the wrong
order launch without a word. :func:`launch` takes every argument by parameter name (the
labels of ``kernel.adj.args``), builds the positional lists Warp needs, and raises a
``TypeError`` naming the kernel and the parameter for a name the kernel lacks, a parameter
left out, one named twice, or outputs that are not the kernel's last parameters.

    launch(pointconv.aggregate_forward_kernel, dim=(n, c),
           inputs=dict(x=x, w=w, idx=idx, m=m, eps=eps), outputs=dict(out=out, denom=denom))

Adjoint launches name their gradient arrays the same way (``adj_inputs``, ``adj_outputs``);
parameters left out there get no gradient (None). Nothing is read back or allocated, so a
launch inside ``wp.ScopedCapture`` (a CUDA graph) is captured as ``wp.launch`` would be.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import warp as wp

__all__ = ["launch", "parameter_names"]


@functools.cache
def parameter_names(kernel: wp.Kernel) -> tuple[str, ...]:
    """The names of ``kernel``'s parameters, in order."""
    return tuple(arg.label for arg in kernel.adj.args)


def _mismatch(kernel: wp.Kernel, names: tuple[str, ...], inputs: Mapping, outputs: Mapping) -> TypeError:
    """What is wrong with ``inputs`` and ``outputs`` for ``kernel`` (they do not name its parameters)."""
    listed = ", ".join(names)
    unknown = [name for name in (*inputs, *outputs) if name not in names]
    if unknown:
        return TypeError(f"{kernel.key}: no parameter {unknown[0]!r} (its parameters: {listed})")
    twice = [name for name in inputs if name in outputs]
    if twice:
        return TypeError(f"{kernel.key}: parameter {twice[0]!r} given as an input and as an output")
    missing = [name for name in names if name not in inputs and name not in outputs]
    if missing:
        return TypeError(f"{kernel.key}: missing parameter {missing[0]!r} (its parameters: {listed})")
    last = ", ".join(names[len(inputs):])
    return TypeError(f"{kernel.key}: outputs must be its last parameters ({last}), got {', '.join(outputs)}")


def _gradients(kernel: wp.Kernel, names: tuple[str, ...], given: Mapping | None, what: str) -> list:
    """The gradient argument of each of ``names`` (None where ``given`` names none)."""
    given = given or {}
    unknown = [name for name in given if name not in names]
    if unknown:
        raise TypeError(f"{kernel.key}: {what} names {unknown[0]!r}, not one of the launch's "
                        f"{what.removeprefix('adj_')} ({', '.join(names) or 'none'})")
    return [given.get(name) for name in names]


def launch(kernel: wp.Kernel, dim, inputs: Mapping[str, Any], outputs: Mapping[str, Any] | None = None, *,
           adj_inputs: Mapping[str, Any] | None = None, adj_outputs: Mapping[str, Any] | None = None, **options):
    """``wp.launch`` with every argument named by its parameter.

    Args:
        kernel: a ``@wp.kernel`` (or one overload of it).
        dim: the launch dimensions.
        inputs, outputs: parameter name -> argument; together they name every parameter once, and
            the outputs are the kernel's last parameters (Warp passes the inputs, then the outputs).
        adj_inputs, adj_outputs: for ``adjoint=True``: input / output parameter name -> its
            gradient array; parameters not named get None.
        options: ``wp.launch``'s other keywords (``device``, ``block_dim``, ``adjoint``, ``stream``,
            ``record_cmd``, ...).

    Returns what ``wp.launch`` returns.
    """
    outputs = outputs or {}
    names = parameter_names(kernel)
    split = len(inputs)
    if split + len(outputs) != len(names):
        raise _mismatch(kernel, names, inputs, outputs)
    try:
        forward_inputs = [inputs[name] for name in names[:split]]
        forward_outputs = [outputs[name] for name in names[split:]]
    except KeyError:
        raise _mismatch(kernel, names, inputs, outputs) from None
    if options.get("adjoint") or adj_inputs is not None or adj_outputs is not None:
        options["adj_inputs"] = _gradients(kernel, names[:split], adj_inputs, "adj_inputs")
        options["adj_outputs"] = _gradients(kernel, names[split:], adj_outputs, "adj_outputs")
    return wp.launch(kernel, dim, inputs=forward_inputs, outputs=forward_outputs, **options)
