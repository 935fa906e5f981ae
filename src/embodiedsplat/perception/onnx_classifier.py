"""EfficientNet-Lite0 crop classifier on ONNX Runtime (CPU), built in memory from the torch module's weights.

On one CPU thread ONNX Runtime runs the network's depthwise and pointwise convolutions about 1.5x faster
than eager torch (docs/perception.md, 7th session). Nothing is downloaded or written: the ONNX graph is
written node by node from the (BatchNorm-folded) :class:`.conse.EfficientNetLite0` that torch uses, for one
fixed square input side (TensorFlow "same" padding becomes static pads), and kept in memory with one
inference session per (side, thread count). Needs the optional packages ``onnx`` and ``onnxruntime``
(:func:`onnxruntime_available`); without them the extractor keeps the torch network.
"""

from __future__ import annotations

import importlib.util
import threading

import numpy as np
import torch
import torch.nn as nn

__all__ = ["OrtCropClassifier", "onnxruntime_available", "efficientnet_lite0_onnx"]

OPSET = 17


def onnxruntime_available() -> bool:
    """True when both ``onnx`` (to build the graph) and ``onnxruntime`` (to run it) are installed (found, not
    imported: importing onnx takes seconds, so it happens at the first crop batch)."""
    try:
        return all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxruntime"))
    except (ImportError, ValueError):
        return False


def _same_pads(size: int, k: int, stride: int) -> tuple[int, int, int]:
    """TensorFlow "same" padding of a square input: (pad before, pad after, output side)."""
    out = -(-size // stride)
    total = max((out - 1) * stride + k - size, 0)
    return total // 2, total - total // 2, out


def _conv_params(conv: nn.Module) -> tuple[torch.Tensor, torch.Tensor | None, int, int, int | None]:
    """(weight [O, I/g, k, k], bias [O] | None, stride, groups, symmetric pad or None for "same")."""
    if isinstance(getattr(conv, "dynamic", None), nn.Conv2d):
        # conse._EvenStride2Conv (recognised by its ``dynamic`` member, not imported: conse imports this module):
        # the wheel's k x k "same" convolution; the (k+1) kernel beside it is its even-input copy
        conv = conv.dynamic
        same = True
    else:
        same = type(conv) is not nn.Conv2d  # the wheel's Conv2dDynamicSamePadding
    if tuple(conv.dilation) != (1, 1) or conv.kernel_size[0] != conv.kernel_size[1] or conv.stride[0] != conv.stride[1]:
        raise ValueError(f"unsupported convolution {conv!r}")
    pad = None if same else int(conv.padding[0])
    return conv.weight.detach(), None if conv.bias is None else conv.bias.detach(), int(conv.stride[0]), \
        int(conv.groups), pad


def efficientnet_lite0_onnx(model: nn.Module, size: int) -> bytes:
    """The serialized ONNX model of ``model`` (a :class:`.conse.EfficientNetLite0`) on square inputs of side
    ``size``: input ``x`` [B, 3, size, size] float32 RGB in [0, 1] (B dynamic), output ``logits`` [B, 1000]
    (ImageNet normalisation, the network, global average pool, classifier), as ``model.classify(
    model.features(x).mean((2, 3)))``. Raises ``ValueError`` for a network of another structure."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    net = model.net
    inits, nodes = [], []
    count = [0]

    def const(name: str, t: torch.Tensor) -> str:
        inits.append(numpy_helper.from_array(np.ascontiguousarray(t.detach().cpu().float().numpy()), name))
        return name

    def fresh(prefix: str) -> str:
        count[0] += 1
        return f"{prefix}{count[0]}"

    clip_lo, clip_hi = const("relu6_lo", torch.tensor(0.0)), const("relu6_hi", torch.tensor(6.0))
    side = [int(size)]

    def conv(x: str, module: nn.Module, relu6: bool) -> str:
        w, b, stride, groups, pad = _conv_params(module)
        k = int(w.shape[-1])
        if pad is None:
            before, after, out = _same_pads(side[0], k, stride)
        else:
            before = after = pad
            out = (side[0] + 2 * pad - k) // stride + 1
        name = fresh("conv")
        inputs = [x, const(name + "_w", w)] + ([const(name + "_b", b)] if b is not None else [])
        y = name + "_y"
        nodes.append(helper.make_node("Conv", inputs, [y], kernel_shape=[k, k], strides=[stride, stride],
                                      pads=[before, before, after, after], group=groups))
        side[0] = out
        if relu6:
            nodes.append(helper.make_node("Clip", [y, clip_lo, clip_hi], [name + "_r"]))
            y = name + "_r"
        return y

    for m in (net._bn0, net._bn1):
        if not isinstance(m, nn.Identity):
            raise ValueError("expected folded BatchNorms")
    nodes.append(helper.make_node("Sub", ["x", const("mean", model.mean.reshape(1, 3, 1, 1))], ["xc"]))
    nodes.append(helper.make_node("Div", ["xc", const("std", model.std.reshape(1, 3, 1, 1))], ["xn"]))
    x = conv("xn", net._conv_stem, True)
    for block in net._blocks:
        a = block._block_args
        if block.has_se or not isinstance(block._swish, nn.ReLU6):
            raise ValueError("expected EfficientNet-Lite blocks (ReLU6, no squeeze-excitation)")
        inp = x
        if a.expand_ratio != 1:
            x = conv(x, block._expand_conv, True)
        x = conv(x, block._depthwise_conv, True)
        x = conv(x, block._project_conv, False)
        if block.id_skip and a.stride == 1 and a.input_filters == a.output_filters:
            y = fresh("add")
            nodes.append(helper.make_node("Add", [x, inp], [y]))
            x = y
    x = conv(x, net._conv_head, True)
    nodes.append(helper.make_node("GlobalAveragePool", [x], ["pooled"]))
    nodes.append(helper.make_node("Flatten", ["pooled"], ["flat"], axis=1))
    nodes.append(helper.make_node("Gemm", ["flat", const("fc_w", net._fc.weight), const("fc_b", net._fc.bias)],
                                  ["logits"], transB=1))
    graph = helper.make_graph(
        nodes, "efficientnet_lite0", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 3, size, size])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["B", 1000])], inits)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="embodiedsplat")
    proto.ir_version = 8  # what every onnxruntime >= 1.14 reads
    onnx.checker.check_model(proto)
    return proto.SerializeToString()


class OrtCropClassifier:
    """``logits(crops)`` of an :class:`.conse.EfficientNetLite0` on ONNX Runtime's CPU provider.

    One graph per crop side (:meth:`prepare`, or at first use) and one session per (side, torch thread count at
    the call), kept by this object (about 0.1-0.3 s each, plus ~1-3 s to import onnx once); ``logits`` is safe
    to call from several threads."""

    def __init__(self, model: nn.Module):
        self.model = model
        self._graphs: dict[int, bytes] = {}
        self._sessions: dict[tuple[int, int], object] = {}
        self._lock = threading.Lock()

    def prepare(self, size: int) -> None:
        """Import onnxruntime and build the graph for crops of side ``size`` now (the seconds of importing onnx
        are then paid at creation, not at the first keyframe); raises ImportError where they do not import."""
        import onnxruntime  # noqa: F401

        with self._lock:
            if int(size) not in self._graphs:
                self._graphs[int(size)] = efficientnet_lite0_onnx(self.model, int(size))

    def session(self, size: int, threads: int):
        key = (int(size), max(1, int(threads)))
        s = self._sessions.get(key)
        if s is None:
            import onnxruntime as ort

            with self._lock:
                s = self._sessions.get(key)
                if s is None:
                    if key[0] not in self._graphs:
                        self._graphs[key[0]] = efficientnet_lite0_onnx(self.model, key[0])
                    so = ort.SessionOptions()
                    so.intra_op_num_threads = key[1]
                    so.inter_op_num_threads = 1
                    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
                    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
                    so.log_severity_level = 3  # errors only: a library does not print warnings
                    so.add_session_config_entry("session.intra_op.allow_spinning", "0")  # no busy-wait on shared cores
                    s = ort.InferenceSession(self._graphs[key[0]], so, providers=["CPUExecutionProvider"])
                    self._sessions[key] = s
        return s

    def logits(self, crops: torch.Tensor) -> torch.Tensor:
        """crops [B, 3, S, S] float32 RGB in [0, 1] (CPU) -> logits [B, 1000] float32 (CPU)."""
        if crops.ndim != 4 or crops.shape[1] != 3 or crops.shape[2] != crops.shape[3]:
            raise ValueError(f"crops: got shape {tuple(crops.shape)}, expected [B, 3, S, S]")
        x = np.ascontiguousarray(crops.detach().cpu().float().numpy())
        out = self.session(crops.shape[-1], torch.get_num_threads()).run(["logits"], {"x": x})[0]
        return torch.from_numpy(out)
