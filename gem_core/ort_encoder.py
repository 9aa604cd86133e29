"""GEM's image encoder (ResNet + FPN) run by ONNX Runtime: the fast float32 encoder on CPUs without AMX.

On a CPU with AMX, oneDNN's bfloat16 convolutions make the PyTorch encoder fast (``encoder_precision:
auto``). Everywhere else PyTorch runs it in float32 through oneDNN, and ONNX Runtime's CPU kernels (MLAS,
with its own AVX2 / AVX-512 code paths) run the same graph ~1.7-2.5x faster (``bench/model.py``, the README
gives the CPUs). :class:`OnnxEncoder` exports the model's encoder once, in memory, for the fixed input shape
of one configuration ([1, N, 3, H, W]), opens an ONNX Runtime session on it, and checks its features
against the PyTorch float32 encoder on a second input before it is used (the eager encoder stays the
reference; ``tests/test_ort_encoder.py`` tests the same).

:func:`choose_encoder_runtime` is the start-up choice of ``encoder_runtime: auto`` by CPU features.

``onnxruntime`` is an optional dependency (in requirements.in, not needed to import gem_core): without it
``auto`` picks PyTorch and asking for ``onnxruntime`` raises a clear error.
"""

from __future__ import annotations

import importlib.util
import io
import warnings

import numpy as np
import torch
from torch import Tensor, nn

from gem_core.backbone import FrameFeatures, ImageEncoder, cpu_has_amx

__all__ = ["ENCODER_RUNTIMES", "OnnxEncoder", "choose_encoder_runtime", "onnxruntime_available"]

ENCODER_RUNTIMES = ("auto", "torch", "onnxruntime")
"""``auto``: :func:`choose_encoder_runtime`; ``torch``: the model's own encoder (eager or TorchScript, float32 or
bfloat16); ``onnxruntime``: :class:`OnnxEncoder` (float32, CPU)."""


def onnxruntime_available() -> bool:
    """Whether the ``onnxruntime`` package can be imported here."""
    return importlib.util.find_spec("onnxruntime") is not None


def choose_encoder_runtime(requested: str, device: torch.device | str, encoder_dtype: torch.dtype) -> tuple[str, str]:
    """The encoder runtime to use and why (a sentence for the logs and /diagnostics).

    ``auto`` is ``onnxruntime`` on a CPU without AMX when the encoder runs float32 and onnxruntime is installed,
    and ``torch`` otherwise: with AMX the bfloat16 PyTorch encoder is faster (``bench/model.py``, shipped SMALL,
    2 threads, Xeon with AMX: encode_frame 26-29 ms bfloat16, 48-49 ms ONNX Runtime float32, 71-80 ms PyTorch
    float32), and on CUDA PyTorch is the runtime.

    Raises:
        ValueError: an unknown runtime; ``onnxruntime`` on a non-CPU device, with a bfloat16 encoder, or
            without the package.
    """
    if requested not in ENCODER_RUNTIMES:
        raise ValueError(f"encoder runtime must be one of {ENCODER_RUNTIMES}, got {requested!r}")
    dev = torch.device(device)
    if requested == "onnxruntime":
        if dev.type != "cpu":
            raise ValueError(f"encoder runtime 'onnxruntime' runs on the CPU; the device is {dev}")
        if encoder_dtype != torch.float32:
            raise ValueError("encoder runtime 'onnxruntime' runs the encoder in float32: set the encoder precision "
                             f"to float32 (it is {encoder_dtype})")
        if not onnxruntime_available():
            raise ValueError("encoder runtime 'onnxruntime': the onnxruntime package is not installed "
                             "(pip install onnxruntime, or `make setup`)")
        return "onnxruntime", "requested"
    if requested == "torch":
        return "torch", "requested"
    if dev.type != "cpu":
        return "torch", f"auto: device {dev}"
    if encoder_dtype != torch.float32:
        return "torch", f"auto: the encoder runs {str(encoder_dtype).removeprefix('torch.')} (AMX)"
    if cpu_has_amx():
        return "torch", "auto: AMX present (the bfloat16 PyTorch encoder is as fast)"
    if not onnxruntime_available():
        return "torch", "auto: no AMX, but onnxruntime is not installed"
    return "onnxruntime", "auto: no AMX, float32 encoder"


class _EncoderGraph(nn.Module):
    """images [1, N, 3, H, W] -> `FrameFeatures.tensors` (the FPN levels the sampler reads, then the depth
    distribution of an encoder with a depth head): what is exported."""

    def __init__(self, encoder: ImageEncoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, images: Tensor) -> tuple[Tensor, ...]:
        return self.encoder(images).tensors()


class OnnxEncoder:
    """The float32 encoder of one GEM as an ONNX Runtime session, for images [1, N, 3, H, W].

    Args:
        encoder: the model's encoder (eval mode, float32 inference dtype, on the CPU); its weights are copied
            into the exported graph, so later changes to them are not seen.
        num_cameras: N; image_size: (H, W) of the network input.
        threads: ONNX Runtime intra-op threads (default: ``torch.get_num_threads()``).
        tolerance: largest difference to the PyTorch encoder accepted by :meth:`check`, relative to the
            largest feature magnitude.

    Raises:
        ValueError: the encoder is not a float32 CPU encoder in eval mode, or the session's features differ from
            PyTorch's by more than ``tolerance``; ImportError: no onnxruntime; RuntimeError from the exporter.
    """

    def __init__(self, encoder: ImageEncoder, num_cameras: int, image_size: tuple[int, int],
                 threads: int | None = None, tolerance: float = 1e-4) -> None:
        import onnxruntime as ort

        if encoder.training or encoder.inference_dtype != torch.float32:
            raise ValueError("OnnxEncoder needs the encoder in eval mode with float32 inference")
        if next(encoder.parameters()).device.type != "cpu":
            raise ValueError("OnnxEncoder needs the encoder on the CPU")
        self.encoder = encoder
        self.shape = (1, num_cameras, 3, *image_size)
        self.strides = encoder.strides
        self.image_size = tuple(image_size)
        self.tolerance = tolerance
        self.has_depth = encoder.depth_head is not None
        outputs = [f"level{s}" for s in self.strides] + (["depth"] if self.has_depth else [])
        example = torch.rand(self.shape, generator=torch.Generator().manual_seed(0))
        buffer = io.BytesIO()
        with torch.inference_mode(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript-based exporter's deprecation and tracer warnings
            # The wrapper in eval mode too: the exporter restores its mode afterwards, recursively.
            torch.onnx.export(_EncoderGraph(encoder).eval(), (example,), buffer, dynamo=False, opset_version=17,
                              input_names=["images"], output_names=outputs)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # No spinning after a run: the refiner's torch threads run next on the same cores.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
        self.threads = options.intra_op_num_threads
        self.check()

    def encode(self, images: Tensor) -> FrameFeatures:
        """Like ``GEM.encode``: images [1, N, 3, H, W] RGB in [0, 1], CPU float32 -> `FrameFeatures`."""
        if tuple(images.shape) != self.shape:
            raise ValueError(f"ONNX encoder: images must be {list(self.shape)}, got {list(images.shape)}")
        x = np.ascontiguousarray(images.detach().cpu().numpy(), dtype=np.float32)
        outs = [torch.from_numpy(o) for o in self.session.run(None, {"images": x})]
        return FrameFeatures.from_tensors(outs, self.strides, self.image_size, self.has_depth)

    @torch.inference_mode()
    def check(self, seed: int = 1) -> float:
        """Largest difference between this session's features and the PyTorch float32 encoder's, on an input
        unlike the export's, relative to the largest feature magnitude (the depth distribution's, a probability,
        absolute).

        Raises:
            ValueError: it exceeds ``tolerance``.
        """
        images = torch.rand(self.shape, generator=torch.Generator().manual_seed(seed))
        ref_feats, got_feats = self.encoder(images), self.encode(images)
        reference, got = ref_feats.levels, got_feats.levels
        scale = max(r.abs().max().item() for r in reference) or 1.0
        diff = max((r - g).abs().max().item() for r, g in zip(reference, got)) / scale
        if ref_feats.depth is not None:
            diff = max(diff, (ref_feats.depth - got_feats.depth).abs().max().item())
        if not diff <= self.tolerance:
            raise ValueError(f"the ONNX Runtime encoder differs from PyTorch's by {diff:.3g} of the largest "
                             f"feature (> {self.tolerance:g}): use encoder_runtime 'torch'")
        return diff
