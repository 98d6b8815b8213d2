"""The live viewers (ovmap.live.rerun_log): a rerun recording of 3 frames and 2 maps, read back."""

import math
from collections import defaultdict

import numpy as np
import pytest
import rerun as rr
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException

from ovmap.config import CONF_DIR, register_configs
from ovmap.data.types import Frame, Masks2D
from ovmap.errors import InputError
from ovmap.live.rerun_log import (
    CAMERA,
    COLOUR,
    COLOUR_IMAGE,
    DEPTH,
    INSTANCES,
    MASKS,
    TRAJECTORY,
    UNASSIGNED,
    WORLD,
    LiveLogger,
    NullLogger,
    RerunLogger,
    build_logger,
    scaled_intrinsics,
    subsample_indices,
)
from ovmap.map import InstanceMap
from ovmap.viz import instance_palette

register_configs()

H, W = 6, 8  # depth; colour is twice as large (ScanNet-like: two cameras, two pinholes)
K = torch.tensor([[10.0, 0.0, 3.5], [0.0, 11.0, 2.5], [0.0, 0.0, 1.0]])
RGB_K = torch.tensor([[20.0, 0.0, 7.5], [0.0, 22.0, 5.5], [0.0, 0.0, 1.0]])
STEPS = [0, 5, 10]  # the timeline is the caller's step, not the frame index
MAP_STEPS = [5, 10]


def _pose(i: int) -> torch.Tensor:
    a = 0.3 * i
    T = torch.eye(4)
    T[:3, :3] = torch.tensor(
        [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]
    )
    T[:3, 3] = torch.tensor([0.5 * i, 1.0, 1.5])
    return T


def _frames_and_masks() -> list[tuple[Frame, Masks2D]]:
    g = torch.Generator().manual_seed(0)
    out = []
    for i in range(3):
        rgb = torch.randint(0, 256, (2 * H, 2 * W, 3), generator=g, dtype=torch.uint8)
        depth = 1.0 + torch.rand(H, W, generator=g)
        labels = torch.randint(0, 4, (2 * H, 2 * W), generator=g, dtype=torch.int32)
        frame = Frame(rgb, depth, K, _pose(i), index=i, rgb_K=RGB_K)
        out.append((frame, Masks2D(labels, torch.ones(3))))
    return out


def _maps() -> list[InstanceMap]:
    g = torch.Generator().manual_seed(1)
    maps = []
    for k in (3, 5):  # the map grows: more instances at the second snapshot
        n = 40
        maps.append(
            InstanceMap(
                "tiny",
                torch.rand(n, 3, generator=g),
                torch.zeros(n, 3, dtype=torch.uint8),
                torch.randint(-1, k, (n,), generator=g),
                torch.rand(k, generator=g),
            )
        )
    return maps


def _read(path) -> dict[str, dict[str, list]]:
    """Entity (no leading /) → component column → [(frame, value)] by frame (None = static)."""
    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in rr.chunk.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        frames = batch.column("frame").to_pylist() if "frame" in batch.schema.names else None
        for name in batch.schema.names:
            if name in ("frame", "log_time") or name.startswith("rerun.controls"):
                continue
            for row, value in enumerate(batch.column(name).to_pylist()):
                out[chunk.entity_path.lstrip("/")][name].append(
                    (None if frames is None else frames[row], value)
                )
    for columns in out.values():
        for rows in columns.values():
            rows.sort(key=lambda r: -1 if r[0] is None else r[0])
    return out


def _image(value) -> np.ndarray:
    """A rerun image's (buffer, format) cell as an (H, W[, C]) array."""
    buffer, fmt = value
    dtypes = {6: np.uint8, 8: np.uint16, 34: np.float32}  # rerun's ChannelDatatype codes
    pixels = np.frombuffer(bytes(buffer[0]), dtype=dtypes[fmt[0]["channel_datatype"]])
    image = pixels.reshape(fmt[0]["height"], fmt[0]["width"], -1)
    return image[..., 0] if image.shape[-1] == 1 else image


def _cells(data, entity, archetype):
    """Rows of (frame, buffer, format) of an image archetype logged at ``entity``."""
    buffers = data[entity][f"{archetype}:buffer"]
    formats = data[entity][f"{archetype}:format"]
    return [(t, (b, f)) for (t, b), (_, f) in zip(buffers, formats, strict=True)]


def _rgba(colours: torch.Tensor) -> list[int]:
    return [(r << 24) | (g << 16) | (b << 8) | 255 for r, g, b in colours.tolist()]


def _log(path, frames, maps, **options):
    with RerunLogger(str(path), **options) as logger:
        for (frame, masks), step in zip(frames, STEPS, strict=True):
            logger.log_frame(frame, masks, step)
            if step in MAP_STEPS:
                logger.log_map(maps[MAP_STEPS.index(step)], None, step)
    return _read(path)


def test_a_recording_reads_back_as_logged(tmp_path):
    frames, maps = _frames_and_masks(), _maps()
    data = _log(tmp_path / "live.rrd", frames, maps, max_points=30)

    assert {WORLD, CAMERA, COLOUR, COLOUR_IMAGE, MASKS, DEPTH, TRAJECTORY, INSTANCES} <= set(data)
    assert UNASSIGNED in data
    assert data[WORLD]["ViewCoordinates:xyz"] == [(None, [[3, 5, 1]])]  # right-handed, Z up

    translations = data[CAMERA]["Transform3D:translation"]
    rotations = data[CAMERA]["Transform3D:mat3x3"]
    assert [t for t, _ in translations] == STEPS  # one row per frame, at its step
    for (frame, _), (_, t), (_, m) in zip(frames, translations, rotations, strict=True):
        pose = frame.cam_to_world
        assert torch.allclose(torch.tensor(t[0]), pose[:3, 3])
        assert torch.allclose(torch.tensor(m[0]).view(3, 3).T, pose[:3, :3])  # column-major

    for entity, k, size in [(COLOUR, RGB_K, [2 * W, 2 * H]), (DEPTH, K, [W, H])]:
        rows = data[entity]["Pinhole:image_from_camera"]
        assert [t for t, _ in rows] == STEPS
        assert all(torch.equal(torch.tensor(v[0]).view(3, 3).T, k) for _, v in rows)
        assert all(v == [size] for _, v in data[entity]["Pinhole:resolution"])
        assert all(v == [[3, 2, 5]] for _, v in data[entity]["Pinhole:camera_xyz"])  # RDF

    masks_rows = _cells(data, MASKS, "SegmentationImage")
    assert [t for t, _ in masks_rows] == STEPS
    for (_, masks), (_, cell) in zip(frames, masks_rows, strict=True):
        assert np.array_equal(_image(cell), masks.labels.numpy())
    for (frame, _), (_, cell) in zip(frames, _cells(data, COLOUR_IMAGE, "Image"), strict=True):
        assert np.array_equal(_image(cell), frame.rgb.numpy())
    for (frame, _), (_, cell) in zip(frames, _cells(data, DEPTH, "DepthImage"), strict=True):
        assert np.array_equal(_image(cell), frame.depth.numpy())
    assert all(v == [1.0] for _, v in data[DEPTH]["DepthImage:meter"])

    strips = data[TRAJECTORY]["LineStrips3D:strips"]
    assert [t for t, _ in strips] == STEPS
    centres = torch.stack([f.cam_to_world[:3, 3] for f, _ in frames])
    assert torch.allclose(torch.tensor(strips[-1][1][0]), centres)  # the camera centres so far

    points = data[INSTANCES]["Points3D:positions"]
    class_ids = data[INSTANCES]["Points3D:class_ids"]
    colours = data[INSTANCES]["Points3D:colors"]
    grey = data[UNASSIGNED]["Points3D:positions"]
    contexts = data[INSTANCES]["AnnotationContext:context"]
    assert [t for t, _ in points] == MAP_STEPS and [t for t, _ in contexts] == MAP_STEPS
    for i, imap in enumerate(maps):
        keep = subsample_indices(40, 30)
        assert len(keep) == 30
        ids = imap.point_instance[keep]
        has = ids >= 0
        assert len(points[i][1]) + len(grey[i][1]) == 30
        assert class_ids[i][1] == ids[has].tolist()
        assert torch.allclose(torch.tensor(points[i][1]), imap.points[keep][has])
        table = instance_palette(torch.arange(imap.num_instances))
        assert colours[i][1] == _rgba(table[ids[has]])
        described = [
            (c["class_id"], c["class_description"]["info"]["label"]) for c in contexts[i][1][0]
        ]
        assert described == [(k, f"instance {k}") for k in range(imap.num_instances)]


def test_image_stride_downscale_and_hidden_unassigned(tmp_path):
    frames, maps = _frames_and_masks(), _maps()
    options = {"image_stride": 2, "downscale": 2, "show_unassigned": False, "max_trajectory": 2}
    data = _log(tmp_path / "live.rrd", frames, maps, max_points=None, **options)

    assert UNASSIGNED not in data
    assert [t for t, _ in data[CAMERA]["Transform3D:translation"]] == STEPS  # poses every frame
    masks_rows = _cells(data, MASKS, "SegmentationImage")
    assert [t for t, _ in masks_rows] == [0, 10]  # images of calls 0 and 2
    for (_, masks), (_, cell) in zip(frames[::2], masks_rows, strict=True):
        assert np.array_equal(_image(cell), masks.labels[::2, ::2].numpy())
    for entity, k, size in [(COLOUR, RGB_K, [W, H]), (DEPTH, K, [W // 2, H // 2])]:
        rows = data[entity]["Pinhole:image_from_camera"]
        assert [t for t, _ in rows] == [0, 10]
        half = torch.tensor(rows[0][1][0]).view(3, 3).T
        assert torch.allclose(half, scaled_intrinsics(k, 2).float())
        assert all(v == [size] for _, v in data[entity]["Pinhole:resolution"])
    # max_trajectory=2: the third centre thins the first two to the first, then adds itself.
    strips = data[TRAJECTORY]["LineStrips3D:strips"]
    want = torch.stack([frames[0][0].cam_to_world[:3, 3], frames[2][0].cam_to_world[:3, 3]])
    assert torch.allclose(torch.tensor(strips[-1][1][0]), want)
    imap = maps[-1]
    has = imap.point_instance >= 0
    assert data[INSTANCES]["Points3D:class_ids"][-1][1] == imap.point_instance[has].tolist()


def test_scaled_intrinsics_round_trip():
    """A point projected with the full K lands, at kept pixels, where the scaled K puts it."""
    xyz = torch.tensor([0.3, -0.2, 2.0], dtype=torch.float64)
    full = K.double() @ xyz
    half = scaled_intrinsics(K, 2) @ xyz
    assert torch.allclose(full[:2] / full[2] / 2, half[:2] / half[2])


def test_subsample_indices():
    a, b = subsample_indices(1000, 100), subsample_indices(1000, 100)
    assert torch.equal(a, b) and len(a) == 100
    assert torch.equal(a, a.unique())  # ascending, no repeats
    assert int(a.min()) >= 0 and int(a.max()) < 1000
    assert torch.equal(subsample_indices(7, 100), torch.arange(7))


def test_null_logger_does_nothing():
    frame, masks = _frames_and_masks()[0]
    with build_logger(None) as logger:
        assert isinstance(logger, NullLogger) and isinstance(logger, LiveLogger)
        logger.log_frame(frame, masks, 0)
        logger.log_map(_maps()[0], None, 0)
    logger.close()


def test_bad_paths_and_uses(tmp_path):
    with pytest.raises(InputError, match="folder of the rerun recording does not exist"):
        RerunLogger(str(tmp_path / "missing" / "live.rrd"))
    with pytest.raises(InputError, match="is a folder"):
        RerunLogger(str(tmp_path))
    with pytest.raises(InputError, match="nowhere to write"):
        RerunLogger(None)
    with pytest.raises(InputError, match="not both"):
        RerunLogger(None, connect="rerun+http://127.0.0.1:9876/relay", spawn=True)
    with pytest.raises(InputError, match="viewer URL 'http://x' not accepted"):
        RerunLogger(None, connect="http://x")
    with pytest.raises(InputError, match="downscale must be an int >= 1; got 0"):
        RerunLogger(str(tmp_path / "a.rrd"), downscale=0)
    with pytest.raises(InputError, match="up must be one of"):
        RerunLogger(str(tmp_path / "a.rrd"), up="z")

    (frame, masks), imap = _frames_and_masks()[0], _maps()[0]
    logger = RerunLogger(str(tmp_path / "a.rrd"))
    with pytest.raises(InputError, match=r"masks must have the colour image's size \(12, 16\)"):
        logger.log_frame(frame, Masks2D(masks.labels[:H, :W].contiguous(), masks.scores), 0)
    with pytest.raises(InputError, match=r"points must have shape \(40, 3\); got \(3, 3\)"):
        logger.log_map(imap, torch.zeros(3, 3), 0)
    with pytest.raises(InputError, match="step must be an int"):
        logger.log_frame(frame, masks, 0.5)
    logger.close()
    logger.close()  # idempotent
    with pytest.raises(InputError, match="closed"):
        logger.log_frame(frame, masks, 1)
    assert (tmp_path / "a.rrd").stat().st_size > 0


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", list(overrides))


def test_viz_group_composes_and_instantiates(tmp_path):
    """``viz`` is no group of ``conf/config.yaml``'s defaults; a primary config adds it."""
    path = tmp_path / "run.rrd"
    cfg = _compose("+viz=rerun", f"viz.path={path}", "viz.max_points=10")
    assert cfg.viz._target_ == "ovmap.live.rerun_log.RerunLogger" and cfg.viz.max_points == 10
    logger = build_logger(cfg.viz)
    assert isinstance(logger, RerunLogger) and logger.max_points == 10
    frame, masks = _frames_and_masks()[0]
    logger.log_frame(frame, masks, 0)
    logger.close()
    assert CAMERA in _read(path)
    assert isinstance(build_logger(_compose("+viz=none").viz), NullLogger)
    with pytest.raises(ConfigCompositionException):
        _compose("+viz=rerun", "viz.pth=x")  # a typo fails at compose time
    with pytest.raises(ConfigCompositionException):
        _compose("+viz=rerun", "viz.downscale=half")
