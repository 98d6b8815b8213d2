"""The viewer's page on a viser server: the cloud in five colourings, filters, the instance
list, a click or a pick shows an instance's best view, text queries, camera frusta; a live run's
snapshot is reloaded as it changes. The page's content comes from ``ovmap.view.page``."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np
import torch

from ovmap.compare import ap_line, scene_ap
from ovmap.errors import OvmapError
from ovmap.query import query_map
from ovmap.view.page import (
    COLOR_MODES,
    ViewData,
    best_view_crop,
    frustum_pose,
    hits_markdown,
    instance_rows,
    pick_instance,
    point_colors,
    rows_markdown,
    visible_points,
)
from ovmap.view.source import ViewSource
from ovmap.viz import error_legend, highlight_colors

log = logging.getLogger("ovmap.view")

MAX_FRUSTA = 60
"""Camera frusta drawn at most (every n-th frame beyond that)."""


def _swatch_md(colour, text: str) -> str:
    if colour is None:
        return text
    r, g, b = colour
    return f'<span style="color:rgb({r},{g},{b})">■</span> {text}'


class Viewer:
    """``ovmap-view``'s server: one page for the maps of a ``ViewSource``.

    Args:
        source: the maps to show.
        host: address to bind (default localhost only).
        port: port to bind (0 = a free one; ``port`` then tells which).
        point_size: initial point size, metres.
        top_k: hits per query.
        poll_s: seconds between checks of a followed live snapshot.
    """

    def __init__(
        self,
        source: ViewSource,
        host: str = "127.0.0.1",
        port: int = 8080,
        point_size: float = 0.02,
        top_k: int = 5,
        poll_s: float = 1.0,
    ):
        import viser

        self.source = source
        self.top_k = top_k
        self.poll_s = poll_s
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+z")
        self.view: ViewData | None = None
        self.file: Path | None = None
        self.selected: int = -1
        self.hits: list[int] = []
        self._stamp = None
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._frusta: list = []
        self._cloud = None
        self._build_gui(point_size)
        self.show(source.files[0])
        self._poller = None
        if source.follow:
            self._poller = threading.Thread(target=self._follow, name="ovmap-view-follow")
            self._poller.daemon = True
            self._poller.start()

    @property
    def port(self) -> int:
        """The port the page is served on."""
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        """The page's address."""
        return f"http://{self.server.get_host()}:{self.port}/"

    def _build_gui(self, point_size: float) -> None:
        gui = self.server.gui
        self.title = gui.add_markdown("**ovmap-view**")
        names = [f.stem if f.name != "latest.npz" else "live" for f in self.source.files]
        self.scene_pick = gui.add_dropdown("scene", names, initial_value=names[0])
        self.mode = gui.add_dropdown("colour", list(COLOR_MODES), initial_value="instance")
        self.size = gui.add_slider("point size", 0.002, 0.1, 0.002, point_size)
        self.min_score = gui.add_slider("min score", 0.0, 1.0, 0.01, 0.0)
        self.show_frusta = gui.add_checkbox("camera frusta", False)
        with gui.add_folder("query"):
            self.query_text = gui.add_text("text", "")
            self.query_button = gui.add_button("search")
            self.answer = gui.add_markdown("")
        with gui.add_folder("instance"):
            self.instance_pick = gui.add_number("instance", -1, min=-1, step=1)
            self.instance_info = gui.add_markdown("click a point, or type an instance id")
            self.crop = gui.add_image(np.full((8, 8, 3), 255, np.uint8), label="best-view crop")
            self.frame_image = gui.add_image(
                np.full((8, 8, 3), 255, np.uint8), label="best-view frame"
            )
        with gui.add_folder("legend"):
            self.legend = gui.add_markdown("")
        with gui.add_folder("instances", expand_by_default=False):
            self.table = gui.add_markdown("")
        self.note = gui.add_markdown("")

        self.scene_pick.on_update(lambda _: self.show(self._file_named(self.scene_pick.value)))
        self.mode.on_update(lambda _: self.refresh())
        self.size.on_update(lambda _: self._resize())
        self.min_score.on_update(lambda _: self.refresh())
        self.show_frusta.on_update(lambda _: self._draw_frusta())
        self.query_button.on_click(lambda _: self.run_query(self.query_text.value))
        self.instance_pick.on_update(lambda _: self.select(int(self.instance_pick.value)))

        @self.server.scene.on_click()
        def _(event) -> None:
            if self.view is None:
                return
            keep = visible_points(self.view, float(self.min_score.value))
            radius = max(2.5 * float(self.size.value), 0.02)
            k = pick_instance(self.view, event.ray_origin, event.ray_direction, radius, keep)
            self.select(k)

    def _file_named(self, name: str) -> Path:
        for f in self.source.files:
            if f.stem == name or (name == "live" and f.name == "latest.npz"):
                return f
        return self.source.files[0]

    def show(self, file: Path) -> None:
        """Loads and shows one map (or tells why it cannot)."""
        with self._lock:
            self._stamp = self.source.stamp(file)
            self.file = file
            if self._stamp is None:
                self.note.content = f"waiting for `{file}` (the live run has not written it yet)"
                return
            try:
                view = self.source.load(file)
            except OvmapError as exc:
                self.note.content = f"cannot show `{file}`: {exc}"
                return
            first = self.view is None
            self.view = view
            if first and view.comparison is not None:
                self.mode.value = "errors"  # fires refresh
            top = float(view.imap.scores.max()) if view.imap.num_instances else 1.0
            self.min_score.max = max(top, 1e-6)
            self.min_score.step = self.min_score.max / 100
            if float(self.min_score.value) > top:
                self.min_score.value = 0.0
            if first:
                self._frame_camera()
            self.hits = []
            self.selected = -1
            self._texts()
            self.refresh()
            self._draw_frusta()

    def _frame_camera(self) -> None:
        pts = self.view.imap.points.numpy()
        lo, hi = pts.min(0), pts.max(0)
        centre = (lo + hi) / 2
        extent = float(np.linalg.norm(hi - lo))
        eye = centre + np.array([-0.3, -0.55, 0.95]) * extent  # above one corner, looking in
        self.server.initial_camera.position = tuple(float(x) for x in eye)
        self.server.initial_camera.look_at = tuple(float(x) for x in centre)

    def _texts(self) -> None:
        view = self.view
        imap = view.imap
        lines = [
            f"**{imap.scene_name}**: {imap.num_instances} instances, {imap.points.shape[0]} points"
        ]
        if view.comparison is not None:
            ap = scene_ap(imap.point_instance, view.gt, name=imap.scene_name, base=view.base)
            lines.append(ap_line(ap))
            self.legend.content = "\n\n".join(
                _swatch_md(c, t) for c, t in error_legend(view.comparison)
            )
        else:
            self.legend.content = "no ground truth: no error colours"
        if self.source.follow:
            frames = imap.provenance.get("num_frames")
            lines.append(
                f"following the live run ({frames} frames so far)"
                if frames
                else "following the live run"
            )
        self.title.content = "\n\n".join(lines)
        self.table.content = rows_markdown(instance_rows(view))
        self.note.content = view.note

    def refresh(self) -> None:
        """Redraws the cloud with the current colouring, filter and highlights."""
        with self._lock:
            if self.view is None:
                return
            colors, why = point_colors(self.view, self.mode.value)
            highlight = [self.selected] if self.selected >= 0 else list(self.hits)
            if highlight:  # the rest greyed, as ovmap-query's pictures draw hits
                imap = self.view.imap
                colors = highlight_colors(torch.from_numpy(colors), imap.point_instance, highlight)
                colors = colors.numpy()
            keep = visible_points(self.view, float(self.min_score.value))
            pts = self.view.imap.points.numpy()[keep]
            self._cloud = self.server.scene.add_point_cloud(
                "/map",
                pts,
                colors[keep],
                point_size=float(self.size.value),
                point_shape="rounded",
                point_shading="flat",  # colours exactly as coded (errors, pairs)
                precision="float32",
            )
            if why:
                self.note.content = why + ("\n\n" + self.view.note if self.view.note else "")

    def _resize(self) -> None:
        with self._lock:
            if self._cloud is not None:
                self._cloud.point_size = float(self.size.value)  # no need to resend the cloud

    def select(self, instance: int) -> None:
        """Shows an instance: its row, its best-view crop and frame; -1 clears."""
        with self._lock:
            if self.view is None:
                return
            k = instance if 0 <= instance < self.view.imap.num_instances else -1
            if int(self.instance_pick.value) != k:
                self.instance_pick.value = k  # its callback selects k
                return
            self.selected = k
            if k < 0:
                self.instance_info.content = "click a point, or type an instance id"
            else:
                row = instance_rows(self.view)[k]
                iou = "-" if row.iou is None else f"{row.iou:.2f}"
                self.instance_info.content = (
                    f"**instance {k}**: score {row.score:.2f}, {row.points} points"
                    + (f", label {row.label}" if row.label else "")
                    + f", IoU {iou}"
                    + (f", {row.status}" if row.status else "")
                    + f"; best view frame {int(self.view.imap.best_view[k])}"
                )
                shown = best_view_crop(self.view, k)
                if shown is None:
                    self.instance_info.content += (
                        " (no best-view image: frames not loaded or not seen)"
                    )
                else:
                    self.frame_image.image, self.crop.image = shown
            self.refresh()

    def run_query(self, text: str) -> list[int]:
        """Answers a text query on the shown map; highlights and returns the top-k instances."""
        with self._lock:
            text = text.strip()
            if self.view is None or not text:
                return []
            imap = self.view.imap
            if imap.features is None:
                self.answer.content = "this map has no CLIP features (made without embed=clip)"
                return []
            encoder, why = self.source.text_encoder(imap.config or self.source.run_config())
            if encoder is None:
                self.answer.content = why
                return []
            hits = query_map(imap, [text], encoder, self.top_k)[0]
            self.hits = [h.instance for h in hits]
            self.selected = -1
            self.answer.content = hits_markdown(text, hits)
            self.refresh()
            return self.hits

    def _draw_frusta(self) -> None:
        with self._lock:
            for handle in self._frusta:
                handle.remove()
            self._frusta = []
            view = self.view
            if view is None or not self.show_frusta.value or view.frames is None:
                return
            n = len(view.frames)
            step = max(1, -(-n // MAX_FRUSTA))
            for i in range(0, n, step):
                frame = view.frames[i]
                fov, aspect, wxyz, position = frustum_pose(frame)
                if not np.isfinite(position).all():
                    continue
                self._frusta.append(
                    self.server.scene.add_camera_frustum(
                        f"/frames/{i}", fov, aspect, scale=0.12, wxyz=wxyz, position=position,
                        color=(40, 40, 40),
                    )
                )  # fmt: skip

    def _follow(self) -> None:
        while not self._stop.wait(self.poll_s):
            file = self.file
            if file is None or self.source.stamp(file) == self._stamp:
                continue
            try:
                self.show(file)
            except Exception:  # a half-visible file on an odd filesystem: try again next tick
                log.exception("reloading %s", file)

    def close(self) -> None:
        """Stops following and shuts the server down."""
        self._stop.set()
        self.server.stop()
