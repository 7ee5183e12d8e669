"""Fuse the decompositions an exporter writes back into the torch ops they came from.

An exporter writes ``nn.Linear`` as ``MatMul`` + ``Add``, attention as ``Mul`` / ``MatMul``
/ ``Softmax`` / ``MatMul`` and exact GELU as ``Div`` / ``Erf`` / ``Add`` / ``Mul`` / ``Mul``;
converted node by node, each becomes several torch ops and as many autograd nodes, where
the native model runs one fused kernel. The rewrites
here compute the same function (the same formula, with the graph's own weights as
parameters, so gradients and fine-tuning are unchanged) in the native op:

- ``MatMul(x, W)`` whose only user is ``Add(b, .)``, ``W`` a 2-D and ``b`` a 1-D
  parameter: ``F.linear(x, W.T, b)``;
- ``softmax((q * a) @ (k_t * b) * c) @ v`` (each scale optional, a ``Div`` or ``Mul`` by a
  constant; softmax over the last axis): ``F.scaled_dot_product_attention``;
- ``x / sqrt(2) -> Erf -> + 1 -> * x -> * 0.5`` (the legacy exporter; the dynamo exporter
  multiplies by 0.5 first, other writers may compute ``x * 0.5`` first or ``x * (1 /
  sqrt(2))``): ``F.gelu(x)``.

A linear layer fuses only with parameter weights (a quantised graph's come from
DequantizeLinear nodes and stay as they are); attention fuses whatever computes its q, k and
v (the fake quantisation before it stays in place). The entry's parity check against
onnxruntime runs on the fused graph.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import fx, nn

__all__ = ["Attention", "Gelu", "Linear", "fuse_decompositions"]

_SQRT2 = math.sqrt(2.0)


class Linear(nn.Module):
    """ONNX ``MatMul(x, weight) + bias`` (``weight`` is ``[in, out]``) as one linear op."""

    def forward(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """``x @ weight + bias``."""
        return F.linear(x, weight.t(), bias)


class Gelu(nn.Module):
    """Exact (erf) GELU, ``x * 0.5 * (1 + erf(x / sqrt(2)))``, as one op."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """GELU of ``x``."""
        return F.gelu(x)


class Attention(nn.Module):
    """Scaled dot-product attention ``softmax(q @ k_t * scale) @ v`` as one op (``k_t`` is
    the keys transposed, as the graph computes them)."""

    def __init__(self, scale: float) -> None:
        super().__init__()
        self.scale = scale

    def forward(self, q: torch.Tensor, k_t: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The attention output."""
        return F.scaled_dot_product_attention(q, k_t.transpose(-2, -1), v, scale=self.scale)


class _Graph:
    """A converted graph's nodes with their ONNX op types and constants, for matching."""

    def __init__(self, gm: fx.GraphModule, op_types: dict[str, str], keep: frozenset[str]) -> None:
        self.gm, self.op_types, self.keep = gm, op_types, keep
        self.parameters = dict(gm.named_parameters())

    def op(self, node: object) -> str:
        """The ONNX op type of a call_module node not in ``keep``, else ``""``."""
        if not isinstance(node, fx.Node) or node.op != "call_module":
            return ""
        target = str(node.target)
        return "" if target in self.keep else self.op_types.get(target, "")

    def binary(self, node: fx.Node, op: str) -> bool:
        """Whether ``node`` is a plain (numpy-broadcasting) binary ``op``."""
        if self.op(node) != op or len(node.args) != 2 or node.kwargs:
            return False
        module = self.gm.get_submodule(str(node.target))
        return getattr(module, "broadcast", None) is None

    def constant(self, node: object, value: float) -> bool:
        """Whether ``node`` is a one-element floating constant equal to ``value``."""
        found = self.scalar(node)
        return found is not None and math.isclose(found, value, rel_tol=1e-6)

    def scalar(self, node: object) -> float | None:
        """The value of a one-element floating constant, else None."""
        if not isinstance(node, fx.Node) or node.op != "get_attr":
            return None
        if str(node.target) in self.parameters:
            return None
        tensor = self.gm.get_buffer(str(node.target))
        return float(tensor) if tensor.is_floating_point() and tensor.numel() == 1 else None

    def parameter(self, node: object, ndim: int) -> torch.Tensor | None:
        if not isinstance(node, fx.Node) or node.op != "get_attr":
            return None
        tensor = self.parameters.get(str(node.target))
        return tensor if tensor is not None and tensor.ndim == ndim else None


def _only_user(node: fx.Node) -> fx.Node | None:
    users = list(node.users)
    return users[0] if len(users) == 1 else None


def _other(node: fx.Node, one: object) -> object:
    first, second = node.args
    return second if first is one else first


def _replace(gm: fx.GraphModule, last: fx.Node, fused: nn.Module, args: tuple[Any, ...]) -> None:
    """Compute ``last`` as ``fused(*args)`` (under ``last``'s module path, so a hook on it
    still sees the same output), then drop the nodes left without users."""
    graph, target = gm.graph, str(last.target)
    gm.delete_submodule(target)
    gm.add_submodule(target, fused)
    with graph.inserting_before(last):
        node = graph.call_module(target, args)
    last.replace_all_uses_with(node)
    pending = [last]
    while pending:
        node = pending.pop()
        if node.users or node.op in ("placeholder", "output"):
            continue
        inputs = node.all_input_nodes
        graph.erase_node(node)  # a get_attr left without users goes too; its tensor stays
        pending.extend(inputs)


def _fuse_linear(graph: _Graph) -> int:
    fused = 0
    for node in list(graph.gm.graph.nodes):
        if graph.op(node) != "MatMul" or len(node.args) != 2 or node.kwargs:
            continue
        x, weight_node = node.args
        weight = graph.parameter(weight_node, 2)
        add = _only_user(node)
        if weight is None or add is None or not graph.binary(add, "Add"):
            continue
        bias_node = _other(add, node)
        bias = graph.parameter(bias_node, 1)
        if bias is None or bias.shape[0] != weight.shape[1] or bias_node is x:
            continue
        _replace(graph.gm, add, Linear(), (x, weight_node, bias_node))
        fused += 1
    return fused


def _gelu_input(graph: _Graph, erf: fx.Node) -> object:
    """The ``x`` of ``erf(x / sqrt(2))`` (or ``x * (1 / sqrt(2))``), or None."""
    scaled = erf.args[0] if len(erf.args) == 1 else None
    if not isinstance(scaled, fx.Node) or _only_user(scaled) is not erf:
        return None
    if graph.binary(scaled, "Div") and graph.constant(scaled.args[1], _SQRT2):
        return scaled.args[0]
    if graph.binary(scaled, "Mul"):
        for x in scaled.args:
            if graph.constant(_other(scaled, x), 1 / _SQRT2):
                return x
    return None


def _gelu_output(graph: _Graph, one_plus: fx.Node, x: object) -> fx.Node | None:
    """The node computing ``x * 0.5 * one_plus`` (in any order), or None."""
    product = _only_user(one_plus)
    if product is None or not graph.binary(product, "Mul"):
        return None
    other = _other(product, one_plus)
    last = _only_user(product)
    last_other = _other(last, product) if last is not None and graph.binary(last, "Mul") else None
    if other is x:  # (x * (1 + erf)) * 0.5: the legacy exporter
        return last if graph.constant(last_other, 0.5) else None
    if graph.constant(other, 0.5):  # x * (0.5 * (1 + erf)): the dynamo exporter
        return last if last_other is x else None
    # (x * 0.5) * (1 + erf)
    if not isinstance(other, fx.Node) or not graph.binary(other, "Mul") or x not in other.args:
        return None
    if graph.constant(_other(other, x), 0.5) and _only_user(other) is product:
        return product
    return None


def _fuse_gelu(graph: _Graph) -> int:
    fused = 0
    for erf in list(graph.gm.graph.nodes):
        if graph.op(erf) != "Erf":
            continue
        x = _gelu_input(graph, erf)
        one_plus = _only_user(erf)
        if x is None or one_plus is None or not graph.binary(one_plus, "Add"):
            continue
        if not graph.constant(_other(one_plus, erf), 1.0):
            continue
        last = _gelu_output(graph, one_plus, x)
        if last is not None:
            _replace(graph.gm, last, Gelu(), (x,))
            fused += 1
    return fused


def _first_input_is(node: fx.Node, value: fx.Node) -> bool:
    return bool(node.args) and node.args[0] is value


def _scaled(graph: _Graph, node: object, consumer: fx.Node) -> tuple[object, float]:
    """``(x, c)`` where ``node`` is ``x * c`` or ``x / c`` used only by ``consumer``; ``(node,
    1.0)`` where it is no such product."""
    if not isinstance(node, fx.Node) or _only_user(node) is not consumer:
        return (node, 1.0)
    if graph.binary(node, "Div"):
        divisor = graph.scalar(node.args[1])
        if divisor is not None and divisor != 0.0:
            return (node.args[0], 1.0 / divisor)
    if graph.binary(node, "Mul"):
        for x in node.args:
            factor = graph.scalar(_other(node, x))
            if factor is not None:
                return (x, factor)
    return (node, 1.0)


def _fuse_attention(graph: _Graph) -> int:
    fused = 0
    for softmax in list(graph.gm.graph.nodes):
        if graph.op(softmax) != "Softmax" or len(softmax.args) != 1:
            continue
        if getattr(graph.gm.get_submodule(str(softmax.target)), "dim", None) != -1:
            continue
        scores = softmax.args[0]
        out = _only_user(softmax)
        if not isinstance(scores, fx.Node) or out is None or graph.op(out) != "MatMul":
            continue
        if not _first_input_is(out, softmax):
            continue
        logits, scale = _scaled(graph, scores, softmax)  # a Div / Mul after q @ k_t, or none
        consumer: fx.Node = softmax if logits is scores else scores
        if not isinstance(logits, fx.Node) or graph.op(logits) != "MatMul":
            continue
        if len(logits.args) != 2 or _only_user(logits) is not consumer:
            continue
        q, q_scale = _scaled(graph, logits.args[0], logits)
        k_t, k_scale = _scaled(graph, logits.args[1], logits)
        _replace(graph.gm, out, Attention(scale * q_scale * k_scale), (q, k_t, out.args[1]))
        fused += 1
    return fused


def fuse_decompositions(
    gm: fx.GraphModule, op_types: dict[str, str], keep: frozenset[str] = frozenset()
) -> dict[str, int]:
    """Fuse ``gm``'s linear, attention and erf-GELU decompositions, in place.

    The fused op takes the module path of the pattern's last node; the modules of the
    other nodes are deleted (a hook on one of them would never fire again).

    Args:
        gm: a converted graph (onnx2torch's ``GraphModule``, weights already parameters).
        op_types: its call_module targets' ONNX op types.
        keep: module paths that must stay as they are (hidden-layer taps): no pattern
            holding one is fused.

    Returns:
        How many of each were fused (``{"linear": n, "gelu": m, "attention": k}``).
    """
    graph = _Graph(gm, op_types, keep)
    counts = {
        "linear": _fuse_linear(graph),
        "gelu": _fuse_gelu(graph),
        "attention": _fuse_attention(graph),
    }
    if any(counts.values()):
        gm.graph.lint()
        gm.delete_all_unused_submodules()
        gm.recompile()
    return counts
