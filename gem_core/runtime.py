"""GEM's streaming inference compiled to TorchScript graphs: the same numbers as eager, without Python per op.

A streaming caller (gem_node) runs two things per keyframe: the encoder on the newest frame's N images,
and the refiner + heads on T cached frames. In eager PyTorch each of those is ~1,000 Python-level op
calls, and every op hands the GIL back and takes it again; in a process whose other threads also run
Python (a ROS executor, a query service) each re-take can wait behind them, and the network runs 1.5-2x
slower than alone (measured on the 2-core CI machine: ``bench/model.py`` and ``bench/node.py``).
:class:`TracedStreamer` traces both parts once with ``torch.jit.trace`` for the fixed shapes of one
configuration (B = 1, T, N, image size): the traced graphs run in TorchScript's C++ interpreter, with the
GIL released for the whole call.

Tracing records one execution, so it is only valid for code whose control flow does not depend on tensor
values. GEM's forward qualifies: its only value-dependent branches are input checks (``GaussianWorld``'s
finite / positive / range checks, run again on the outputs here) and nn.MultiheadAttention's shape
checks. :meth:`TracedStreamer.check` compares traced and eager outputs on a second, different input; the
constructor runs it and raises if they differ.

TorchScript is deprecated in favour of ``torch.compile`` / ``torch.export`` but still ships (torch 2.13); the
eager path stays the reference and the fallback (gem_node parameter ``network_runtime: eager``).
"""

from __future__ import annotations

import dataclasses
import warnings

import torch
from torch import Tensor, nn

from gem_core.backbone import FrameFeatures
from gem_core.gaussians import FullGaussianWorld, GaussianWorld
from gem_core.model import GEM, GEMInput

__all__ = ["TracedStreamer"]

_GEOMETRY_FIELDS = ("intrinsics", "cam_to_ego", "ego_to_current", "frame_times", "ego_state", "ego_history")


class _EncodeGraph(nn.Module):
    """images [B, N, 3, H, W] -> `FrameFeatures.tensors` (the FPN levels the sampler uses, the depth distribution)."""

    def __init__(self, model: GEM) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: Tensor) -> tuple[Tensor, ...]:
        return self.model.encode(images).tensors()


class _RefineGraph(nn.Module):
    """Geometry tensors + T frames' flattened `FrameFeatures.tensors` -> the world's fields + waypoints, as a tuple."""

    def __init__(self, model: GEM, strides: tuple[int, ...], image_size: tuple[int, int]) -> None:
        super().__init__()
        self.model = model
        self.strides = strides
        self.image_size = image_size
        self.world_fields: tuple[str, ...] = ()

    def forward(self, intrinsics: Tensor, cam_to_ego: Tensor, ego_to_current: Tensor, frame_times: Tensor,
                ego_state: Tensor, ego_history: Tensor, *levels: Tensor) -> tuple[Tensor, ...]:
        depth = bool(self.model.cfg.depth_bins)
        per = len(self.strides) + int(depth)
        b, t, n = intrinsics.shape[:3]
        features = [FrameFeatures.from_tensors(levels[k * per:(k + 1) * per], self.strides, self.image_size, depth)
                    for k in range(t)]
        h, w = self.image_size
        inp = GEMInput(images=intrinsics.new_zeros(1, 1, 1, 1, 1, 1).expand(b, t, n, 3, h, w),
                       intrinsics=intrinsics, cam_to_ego=cam_to_ego, ego_to_current=ego_to_current,
                       frame_times=frame_times, ego_state=ego_state, ego_history=ego_history)
        out = self.model(inp, features=features)
        self.world_fields = tuple(f.name for f in dataclasses.fields(out.world))
        return tuple(getattr(out.world, name) for name in self.world_fields) + (out.waypoints,)


class TracedStreamer:
    """The encoder and the cached-feature forward of one GEM (eval mode), traced for batch size 1.

    Args:
        model: the model, in eval mode, on its device, its encoder precision already set
            (``model.encoder.set_inference_dtype``); it must not change afterwards (the graphs share its
            parameters but bake in its structure and precision).
        tolerance: largest absolute difference to eager accepted by the self-check.
        trace_encoder: False leaves the encoder untraced (a caller that encodes elsewhere, e.g. on ONNX Runtime:
            :meth:`encode` then refuses); the refiner graph is traced either way.

    Raises:
        ValueError: the model is in training mode, or the traced graphs do not reproduce eager (see
            :meth:`check`); RuntimeError from the tracer if the model cannot be traced.
    """

    def __init__(self, model: GEM, tolerance: float = 1e-4, trace_encoder: bool = True) -> None:
        if model.training:
            raise ValueError("TracedStreamer needs the model in eval mode (model.eval())")
        self.model = model
        self.cfg = model.cfg
        self.device = next(model.parameters()).device
        self.tolerance = tolerance
        example = GEMInput.example(self.cfg, seed=0).to(self.device)
        with torch.inference_mode(), warnings.catch_warnings():
            # The tracer warns about each value-dependent branch it freezes: GaussianWorld's input checks
            # and MultiheadAttention's shape checks (see the module docstring); check() below is the test.
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            images = example.images[:, -1]
            self._encode = (torch.jit.trace(_EncodeGraph(model), (images,), check_trace=False)
                            if trace_encoder else None)
            features = [model.encode(example.images[:, k]) for k in range(self.cfg.num_history)]
            self.strides, self.image_size = features[0].strides, features[0].image_size
            refine = _RefineGraph(model, self.strides, self.image_size)
            self._refine = torch.jit.trace(refine, self._refine_args(example, features), check_trace=False)
            self._world_fields = refine.world_fields
        self.check()

    def _refine_args(self, inp: GEMInput, features: list[FrameFeatures]) -> tuple[Tensor, ...]:
        return tuple(getattr(inp, name) for name in _GEOMETRY_FIELDS) + tuple(x for ff in features for x in ff.tensors())

    @torch.inference_mode()
    def encode(self, images: Tensor) -> FrameFeatures:
        """Like ``GEM.encode``: images [1, N, 3, H, W] RGB in [0, 1] -> `FrameFeatures`."""
        if self._encode is None:
            raise ValueError("this TracedStreamer was built with trace_encoder=False: encode with the model")
        expected = (1, self.cfg.num_cameras, 3, *self.cfg.image_size)
        if tuple(images.shape) != expected:
            raise ValueError(f"traced encoder: images must be {list(expected)}, got {list(images.shape)}")
        return FrameFeatures.from_tensors(self._encode(images), self.strides, self.image_size, bool(self.cfg.depth_bins))

    @torch.inference_mode()
    def forward(self, inp: GEMInput, features: list[FrameFeatures]) -> tuple[GaussianWorld | FullGaussianWorld, Tensor]:
        """Like ``GEM.forward(inp, features=...)`` for B = 1: returns (world, waypoints [1, K, 2]).

        ``inp.images`` is not used (pass a zero-stride tensor of the right shape); the world is built (and so
        checked: finite, positive scales, opacity in [0, 1]) like the eager one.
        """
        t, n = self.cfg.num_history, self.cfg.num_cameras
        if len(features) != t or inp.intrinsics.shape[:3] != (1, t, n):
            raise ValueError(f"traced forward: needs B = 1, T = {t} frames of N = {n} cameras, got intrinsics "
                             f"{list(inp.intrinsics.shape)} and {len(features)} feature frames")
        outs = self._refine(*self._refine_args(inp, features))
        world_type = FullGaussianWorld if self.cfg.covariance == "full4d" else GaussianWorld
        world = world_type(**dict(zip(self._world_fields, outs[:-1])))
        return world, outs[-1]

    @torch.inference_mode()
    def check(self, seed: int = 1) -> float:
        """Largest absolute difference between the traced and the eager outputs on an input unlike the trace's
        (other images, ego speed and history), over the features, the world's fields and the waypoints.

        Raises:
            ValueError: the difference exceeds ``tolerance``.
        """
        inp = GEMInput.example(self.cfg, speed=11.0, seed=seed).to(self.device)
        inp.ego_state = inp.ego_state + torch.tensor([0.0, 0.3, 0.5, -0.2, 0.05], device=self.device)
        eager_feats = [self.model.encode(inp.images[:, k]) for k in range(self.cfg.num_history)]
        diff = 0.0
        if self._encode is not None:
            traced_feats = [self.encode(inp.images[:, k]) for k in range(self.cfg.num_history)]
            diff = max((a - b).abs().max().item() for fe, ft in zip(eager_feats, traced_feats)
                       for a, b in zip(fe.tensors(), ft.tensors()))
        eager = self.model(inp, features=eager_feats)
        world, waypoints = self.forward(inp, eager_feats)
        for name in self._world_fields:
            diff = max(diff, (getattr(eager.world, name) - getattr(world, name)).abs().max().item())
        diff = max(diff, (eager.waypoints - waypoints).abs().max().item())
        if not diff <= self.tolerance:
            raise ValueError(f"the traced GEM differs from eager by {diff:.3g} (> {self.tolerance:g}): "
                             "use the eager runtime")
        return diff
