"""``device=cuda``: the whole pipeline on one device, checked on a simulated GPU and a real one.

Without a GPU the pipeline runs under ``ovmap.testing.fake_cuda``, which raises wherever a
CPU tensor meets a CUDA one (as CUDA does) while computing on the CPU, so its map must equal the
CPU run's exactly. The ``gpu``-marked tests run the same comparison on a real GPU.
"""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from torch import Tensor

from eval import evaluate, get_benchmark
from ovmap.config import CONF_DIR, register_configs
from ovmap.data.types import Frame, ListFrameSource, Masks2D, Scene
from ovmap.embed.clip import ClipEncoder
from ovmap.embed.stage import EmbedStage
from ovmap.errors import InputError
from ovmap.job import eval_scene_of
from ovmap.map import InstanceMap
from ovmap.ops.superpoints import segment_mesh
from ovmap.run import run
from ovmap.synthetic import make_synthetic_scene
from ovmap.testing import PIPELINE_VARIANTS, DeviceMismatch, FakeCudaTensor, fake_cuda, torch_ops
from ovmap.utils.device import resolve_device

register_configs()


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        # the framework's default pipeline; PIPELINE_VARIANTS adds experiment=ovmap_paper
        return compose("config", ["dataset.preset=tiny", *overrides])


@pytest.fixture(scope="module")
def scene():
    """The tiny scene, with precomputed superpoints as ScanNet's segs.json would give."""
    s = make_synthetic_scene("tiny", seed=0)
    s.superpoints = segment_mesh(s.points, s.faces, 0.05, 20, relabel=True)
    return s


def _map(scene, *overrides) -> InstanceMap:
    cfg = _cfg(*overrides)
    return instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))


def _assert_same_map(a: InstanceMap, b: InstanceMap) -> None:
    assert torch.equal(a.point_instance, b.point_instance)
    assert torch.equal(a.best_view, b.best_view)
    torch.testing.assert_close(a.scores, b.scores)


# --- the device setting --------------------------------------------------------------------


def test_resolve_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device(None) == resolve_device("auto")
    for bad in ("tpu", "gpu", "meta"):
        with pytest.raises(InputError, match="cpu, cuda, cuda:<index> or auto"):
            resolve_device(bad)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_cuda_without_gpu_is_a_clear_error():
    with pytest.raises(InputError, match=r"device=cuda asked for.*use device=cpu or device=auto"):
        resolve_device("cuda")
    cfg = _cfg("device=cuda")
    with pytest.raises(InputError, match="device=cuda"):
        instantiate(cfg.pipeline).run(make_synthetic_scene("tiny", seed=0), None)


def test_gpu_index_beyond_visible_gpus_is_a_clear_error():
    with fake_cuda():
        assert resolve_device("cuda:0") == torch.device("cuda", 0)
        with pytest.raises(InputError, match="only 1 GPU"):
            resolve_device("cuda:3")


def test_device_reaches_every_model_config():
    cfg = _cfg("device=cuda:1", "embed=clip", "segmenter=sam", "segmenter.checkpoint=null")
    assert cfg.pipeline.device == "cuda:1"
    assert cfg.embed.encoder.device == "cuda:1" and cfg.segmenter.device == "cuda:1"
    assert _cfg("experiment=frame_baseline", "device=auto").pipeline.device == "auto"


# --- the simulated GPU catches what a real one would ---------------------------------------


def test_fake_cuda_raises_where_cuda_would():
    with fake_cuda():
        x = torch.arange(4, device="cuda")
        assert x.device == torch.device("cuda", 0) and x.is_cuda
        assert (x + torch.tensor(1)).device.type == "cuda"  # 0-dim CPU tensors mix, as on CUDA
        assert x[torch.tensor([0, 2])].tolist() == [0, 2]  # CPU indices into CUDA, as on CUDA
        with pytest.raises(DeviceMismatch, match="two devices"):
            x + torch.zeros(4)
        with pytest.raises(DeviceMismatch, match="two devices"):
            torch.cat([x, torch.zeros(2, dtype=torch.int64)])
        with pytest.raises(DeviceMismatch, match="indices"):
            torch.zeros(4)[x]
        with pytest.raises(TypeError, match="numpy"):
            x.numpy()
        with pytest.raises(DeviceMismatch, match="generator"):
            torch.rand(3, generator=torch.Generator().manual_seed(0), device="cuda")
        assert x.cpu().device.type == "cpu" and x.cpu().numpy().tolist() == [0, 1, 2, 3]
        y = torch.zeros(4).to(x.device)
        assert y.device.type == "cuda" and torch.zeros_like(y).device.type == "cuda"
        assert y.to(torch.int64).device.type == "cuda" and y.new_zeros(2).device.type == "cuda"
        assert torch.from_numpy(x.cpu().numpy()).device.type == "cpu"


def test_fake_cuda_catches_a_forgotten_device():
    def forgets(points: Tensor) -> Tensor:
        count = torch.zeros(points.shape[0])  # bug: should be device=points.device
        return count + points[:, 0]

    with fake_cuda():
        pts = torch.rand(5, 3).to("cuda")
        with pytest.raises(DeviceMismatch):
            forgets(pts)


# --- the pipeline on the simulated GPU -----------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("overrides", PIPELINE_VARIANTS, ids=lambda o: " ".join(o) or "default")
def test_pipeline_on_fake_cuda_equals_cpu(scene, overrides):
    """The simulated GPU runs the tensor ops: the CPU map it must equal is the one made with
    them too (``torch_ops``: not the numba CPU kernels, which project in float64)."""
    cpu = _map(scene, *torch_ops(overrides))
    with fake_cuda() as mode:
        gpu = _map(scene, "device=cuda", *overrides)
    assert mode.calls > 1000  # the stages really ran under the simulated device
    assert gpu.provenance["device"] == "cuda" and cpu.provenance["device"] == "cpu"
    for t in (gpu.point_instance, gpu.scores, gpu.best_view, gpu.points, gpu.colors):
        assert not isinstance(t, FakeCudaTensor)  # the map comes back on the CPU
    _assert_same_map(gpu, cpu)
    assert gpu.num_instances > 3


@pytest.mark.slow
def test_main_job_on_fake_cuda_scores_like_cpu(tmp_path):
    cfg = _cfg(*torch_ops(["export_benchmark=true", "export_ply=true"]))
    ap_cpu = run(cfg, tmp_path / "cpu")
    with fake_cuda():
        ap_gpu = run(
            _cfg("device=cuda", "export_benchmark=true", "export_ply=true"), tmp_path / "gpu"
        )
    assert ap_gpu == pytest.approx(ap_cpu, abs=1e-12) and ap_cpu > 0.2
    name = next((tmp_path / "cpu" / "maps").glob("*.npz")).name
    a, b = (InstanceMap.load(tmp_path / d / "maps" / name) for d in ("cpu", "gpu"))
    _assert_same_map(a, b)
    assert (tmp_path / "gpu" / "ply" / name.replace(".npz", ".ply")).is_file()
    assert b.provenance["device"] == "cuda"


class _DeviceMeanColour(ClipEncoder):
    """Mean-colour features computed on ``device``, asserting the crops arrive there."""

    image_size, dim = 1, 3

    def __init__(self, device: str):
        self.device = torch.device(device)

    def preprocess(self, crop: Tensor) -> Tensor:
        return crop.float().mean(dim=(0, 1)).reshape(3, 1, 1)

    def encode_images(self, images: Tensor) -> Tensor:
        assert images.device.type == self.device.type
        w = torch.ones(3, device=self.device)  # a device-side weight: a CPU batch would raise
        return torch.nn.functional.normalize(images.flatten(1) * w, dim=-1)

    def encode_text(self, texts: list[str]) -> Tensor:
        table = {"red": [1.0, 0, 0], "green": [0, 1.0, 0], "blue": [0, 0, 1.0]}
        return torch.tensor([table[t] for t in texts], device=self.device)


def test_embed_and_query_on_fake_cuda(scene):
    imap = _map(scene)
    frames = ListFrameSource([scene.frames[i] for i in range(len(scene.frames))])
    held = Scene(scene.name, scene.points, scene.colors, scene.faces, frames, scene.gt)
    cpu = EmbedStage(_DeviceMeanColour("cpu"), views="topk", top_k=2, levels=2)(imap, held)
    with fake_cuda():
        gpu_stage = EmbedStage(_DeviceMeanColour("cuda"), views="topk", top_k=2, levels=2)
        gpu = gpu_stage(imap, held)
        assert not isinstance(gpu, FakeCudaTensor)
        imap.features = gpu
        hits = imap.query(["red", "blue"], top_k=2, encoder=_DeviceMeanColour("cuda"))
    torch.testing.assert_close(gpu, cpu)
    assert len(hits) == 2 and all(len(h) == 2 for h in hits)


def test_frames_and_masks_move_with_to():
    f = Frame(
        torch.zeros(2, 3, 3, dtype=torch.uint8),
        torch.ones(2, 3),
        torch.eye(3),
        torch.eye(4),
        0,
        instance_ids=torch.zeros(2, 3, dtype=torch.int64),
    )
    m = Masks2D(torch.ones(2, 3, dtype=torch.int32), torch.tensor([0.5]))
    assert f.to("cpu") is f and m.to("cpu") is m
    with fake_cuda():
        g, n = f.to("cuda"), m.to("cuda")
        assert {t.device.type for t in (g.rgb, g.depth, g.K, g.cam_to_world, g.instance_ids)} == {
            "cuda"
        }
        assert n.labels.device.type == "cuda" and n.scores.device.type == "cuda"
        assert g.name == f.name and g.index == f.index


# --- a real GPU ----------------------------------------------------------------------------


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("overrides", PIPELINE_VARIANTS, ids=lambda o: " ".join(o) or "ovmap_paper")
def test_pipeline_on_cuda_matches_cpu(scene, overrides):
    cpu = _map(scene, *overrides)
    gpu = _map(scene, "device=cuda", *overrides)
    assert gpu.provenance["device"].startswith("cuda")
    assert gpu.point_instance.device.type == "cpu" and gpu.scores.device.type == "cpu"
    # Float reductions may round differently on the GPU: ask for the same quality, not bits.
    bench = get_benchmark("class_agnostic")
    ap = [
        evaluate([eval_scene_of(m, scene.gt.instance_ids, True)], bench).summary()
        for m in (cpu, gpu)
    ]
    for key in ("ap", "ap50", "ap25"):
        assert abs(ap[0][key] - ap[1][key]) <= 0.02, (key, ap)
