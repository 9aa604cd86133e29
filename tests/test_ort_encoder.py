"""The ONNX Runtime encoder (gem_core.ort_encoder) against its reference, the PyTorch float32 encoder."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from gem_core.config import SMALL
from gem_core.model import GEM, GEMInput
from gem_core.ort_encoder import OnnxEncoder, choose_encoder_runtime
from gem_core.streaming import StreamingEngine

pytest.importorskip("onnxruntime")

TINY = replace(SMALL, num_gaussians=128, image_size=(64, 112))


def _model(cfg, seed: int = 0) -> GEM:
    torch.manual_seed(seed)
    return GEM(cfg).eval()


@pytest.mark.parametrize("cameras, image_size", [(6, (64, 112)), (2, (96, 160))])
def test_features_equal_the_pytorch_encoder(cameras: int, image_size: tuple[int, int]) -> None:
    cfg = replace(TINY, num_cameras=cameras, image_size=image_size)
    model = _model(cfg)
    onnx = OnnxEncoder(model.encoder, cameras, image_size, threads=1)
    assert not model.encoder.training  # the export leaves the mode as it was
    for seed in (3, 4):
        images = torch.rand(1, cameras, 3, *image_size, generator=torch.Generator().manual_seed(seed))
        with torch.inference_mode():
            reference = model.encode(images)
        got = onnx.encode(images)
        assert got.strides == reference.strides and got.image_size == reference.image_size
        for ref, out in zip(reference.levels, got.levels):
            assert out.shape == ref.shape and out.dtype == torch.float32
            scale = ref.abs().max().item()
            torch.testing.assert_close(out, ref, rtol=0, atol=1e-5 * scale)
    with pytest.raises(ValueError, match="images must be"):
        onnx.encode(torch.rand(1, cameras, 3, image_size[0] + 8, image_size[1]))


def test_engine_with_the_onnx_encoder_forecasts_what_the_pytorch_one_does() -> None:
    model = _model(TINY, seed=1)
    reference = StreamingEngine(model, encoder_runtime="torch")
    fast = StreamingEngine(model, encoder_runtime="onnxruntime")
    assert fast.encoder_runtime == "onnxruntime" and fast.onnx_encoder is not None, fast.encoder_note
    inp = GEMInput.example(TINY, speed=6.0, seed=2)
    with torch.inference_mode():
        feats_ref = [model.encode(inp.images[:, k]) for k in range(TINY.num_history)]
        feats_fast = [fast.onnx_encoder.encode(inp.images[:, k]) for k in range(TINY.num_history)]
        world_ref = reference.model(inp, features=feats_ref).world
        world_fast = fast.model(inp, features=feats_fast).world
    for name in ("means", "scales", "opacity", "vel_dyn", "logits"):
        torch.testing.assert_close(getattr(world_fast, name), getattr(world_ref, name), rtol=1e-3, atol=1e-4,
                                   msg=lambda m, n=name: f"{n}: {m}")
    # TorchScript beside it traces the refiner only (the encoder runs on ONNX Runtime), and still checks it
    traced = StreamingEngine(model, runtime="torchscript", encoder_runtime="onnxruntime")
    assert traced.runtime == "torchscript" and traced.onnx_encoder is not None, traced.runtime_note
    with pytest.raises(ValueError, match="trace_encoder=False"):
        traced.traced.encode(inp.images[:, 0])
    with torch.inference_mode():
        world_traced, _ = traced.traced.forward(inp, feats_fast)
    torch.testing.assert_close(world_traced.means, world_fast.means, rtol=1e-4, atol=1e-4)


def test_runtime_choice_and_refusals() -> None:
    assert choose_encoder_runtime("torch", "cpu", torch.float32) == ("torch", "requested")
    assert choose_encoder_runtime("onnxruntime", "cpu", torch.float32) == ("onnxruntime", "requested")
    # auto: never ONNX Runtime for a bfloat16 encoder or off the CPU; on a float32 CPU encoder it is ONNX Runtime
    # exactly when the CPU has no AMX
    assert choose_encoder_runtime("auto", "cpu", torch.bfloat16)[0] == "torch"
    assert choose_encoder_runtime("auto", "cuda", torch.float32)[0] == "torch"
    from gem_core.backbone import cpu_has_amx
    runtime, why = choose_encoder_runtime("auto", "cpu", torch.float32)
    assert runtime == ("torch" if cpu_has_amx() else "onnxruntime") and why.startswith("auto")
    with pytest.raises(ValueError, match="float32"):
        choose_encoder_runtime("onnxruntime", "cpu", torch.bfloat16)
    with pytest.raises(ValueError, match="CPU"):
        choose_encoder_runtime("onnxruntime", "cuda", torch.float32)
    with pytest.raises(ValueError, match="must be one of"):
        choose_encoder_runtime("openvino", "cpu", torch.float32)
    model = _model(TINY)
    model.train()
    with pytest.raises(ValueError, match="eval mode"):
        OnnxEncoder(model.encoder, TINY.num_cameras, TINY.image_size)
