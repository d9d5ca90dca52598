"""Decoder operation orders of the Sparse4D-style heads, validated at construction, and their layer list."""
from __future__ import annotations

from typing import Callable, List, Mapping, Sequence

from torch import nn

from ddeval.errors import InputError

DECODER_OPS = ("temp_gnn", "gnn", "norm", "deformable", "ffn", "refine")


def sparse4d_operation_order(num_decoder: int = 6, num_single_frame_decoder: int = 1,
                             first_gnn: bool = False) -> List[str]:
    """The SparseDrive operation order.

    Single-frame layers are gnn, norm, deformable, ffn, norm, refine; temporal layers put temp_gnn first.
    The detection head drops the first gnn + norm (`first_gnn=False`), the map head keeps them (`first_gnn=True`).
    """
    single = ["gnn", "norm", "deformable", "ffn", "norm", "refine"]
    temporal = ["temp_gnn"] + single
    order = single * num_single_frame_decoder + temporal * (num_decoder - num_single_frame_decoder)
    return order if first_gnn else order[2:]


def validate_operation_order(order: Sequence[str], where: str = "operation_order",
                             ops: Sequence[str] = DECODER_OPS) -> List[str]:
    """Return `order` as a list; raise InputError naming the position and the valid `ops` on an unknown entry."""
    for i, op in enumerate(order):
        if op not in ops:
            raise InputError(f"{where}[{i}]", f"one of {', '.join(ops)}", repr(op),
                             "fix the op name; unknown ops are never skipped")
    if order and order[-1] != "refine":
        raise InputError(f"{where}[-1]", "'refine' (every decoder layer ends with a refine)", repr(order[-1]))
    return list(order)


class DecoderLayers(nn.ModuleList):
    """One module per entry of a validated operation order (`layers.{i}` as in the reference's `layers` list).

    After building, the reference's head init runs: Xavier-uniform on every parameter with more than one
    dimension of every non-refine layer, then each module's own `init_weights()` (e.g. the DFA zeroes its
    weight fc), so a layer keeps its special init.

    Args:
        operation_order: op names from DECODER_OPS.
        builders: op name -> zero-argument factory returning a new module for that op.
        where: name used in error messages, e.g. "det_head.operation_order".
        ops: the op names this decoder accepts (DECODER_OPS; the motion planner has its own set).
    """

    def __init__(self, operation_order: Sequence[str], builders: Mapping[str, Callable[[], nn.Module]],
                 where: str = "operation_order", ops: Sequence[str] = DECODER_OPS):
        self.operation_order = validate_operation_order(operation_order, where, ops)
        missing = sorted({op for op in self.operation_order if op not in builders})
        if missing:
            raise InputError(f"{where} builders", f"a builder for every op used ({sorted(set(operation_order))})",
                             f"none for {missing}")
        super().__init__([builders[op]() for op in self.operation_order])
        for op, layer in zip(self.operation_order, self):
            if op == "refine":
                continue
            for p in layer.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)
            for m in layer.modules():
                if hasattr(m, "init_weights"):
                    m.init_weights()
