"""The viewer's page on a viser server: the cloud in five colourings, filters, the instance
list, a click or a pick shows an instance's best view, text queries, camera frusta; a live run's
snapshot is reloaded as it changes. Who may load the page is ``AccessPolicy``'s; the page's
content comes from ``ovmap.view.page``."""

from __future__ import annotations

import contextlib
import errno
import http
import ipaddress
import logging
import os
import socket
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import torch

from ovmap.compare import ap_line, scene_ap
from ovmap.errors import InputError, OvmapError
from ovmap.live.folder import LATEST
from ovmap.query import query_map
from ovmap.utils.extras import require
from ovmap.view.page import (
    COLOR_MODES,
    NO_INSTANCES,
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


LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
"""The loopback addresses: binding one of them serves the page under all three names."""

WILDCARD_HOSTS = ("0.0.0.0", "::", "")
"""Addresses that bind every interface."""


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the page on this machine (``localhost``, ``127.x.y.z``,
    ``::1``).

    Example:
        >>> is_loopback("127.0.0.1"), is_loopback("localhost"), is_loopback("0.0.0.0")
        (True, True, False)
    """
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def split_host(value: str, what: str = "Host") -> tuple[str, int | None]:
    """``NAME``, ``NAME:PORT``, ``[V6]`` or ``[V6]:PORT`` (an HTTP ``Host`` header's form) as
    ``(name lower-cased, without brackets; port or None)``.

    Raises:
        InputError: ``value`` is not of that form (``what`` names it in the message).

    Example:
        >>> split_host("LocalHost:8080"), split_host("[::1]:80"), split_host("viewer.example")
        (('localhost', 8080), ('::1', 80), ('viewer.example', None))
    """
    bad = InputError(f"{what} must be NAME, NAME:PORT or [IPV6]:PORT; got {value!r}")
    if value.startswith("["):
        name, sep, rest = value[1:].partition("]")
        if not sep or (rest and not rest.startswith(":")):
            raise bad
        port = rest[1:] if rest else None
    elif value.count(":") > 1:  # a bare IPv6 address (no port can follow it unbracketed)
        name, port = value, None
    else:
        name, _, port = value.partition(":") if ":" in value else (value, "", None)
    if not name or any(c.isspace() or c in "/@?#" for c in name):
        raise bad
    if port is not None and not (port.isdigit() and 0 < int(port) < 65536):
        raise bad
    return name.lower(), None if port is None else int(port)


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class AccessPolicy:
    """Which requests the viewer answers: the page, its assets and its websocket alike.

    A request is answered when

    - its one ``Host`` header names the bound address and port: for a loopback address
      (127.0.0.1, localhost, ::1) any of ``127.0.0.1:PORT``, ``localhost:PORT``,
      ``[::1]:PORT``; for an address binding every interface (0.0.0.0, ::) those and any IP
      address with ``:PORT`` (a DNS-rebinding page always sends its own domain name, never an
      IP); otherwise the address itself; or it is one of ``allow_hosts``. This refuses DNS
      rebinding: a page of ``attacker.example`` whose name was re-pointed to 127.0.0.1.
    - its ``Origin`` header, when it has one, is the page's own origin (``http://`` or
      ``https://`` followed by the request's ``Host``) or one of ``allow_origins``. This
      refuses cross-site websocket hijacking: a page of another site open in the user's
      browser connecting to ``ws://127.0.0.1:PORT``.

    A request without ``Origin`` is answered (the Host rule still applies): browsers send
    ``Origin`` with every websocket handshake and every cross-origin request, so only a
    non-browser client (Python's ``websockets``, curl) omits it, and such a program on this
    machine could reach the port whatever the viewer checked.

    Args:
        host: the address the server binds.
        allow_hosts: further ``Host`` values, e.g. a reverse proxy's public name: ``NAME``
            (any port, or none) or ``NAME:PORT``.
        allow_origins: further ``Origin`` values, ``scheme://name[:port]``, e.g.
            ``https://viewer.example.org`` for a page served through a TLS proxy.

    Raises:
        InputError: an ``allow_hosts`` or ``allow_origins`` entry is malformed.

    Example:
        >>> policy = AccessPolicy("127.0.0.1")
        >>> policy.refusal("localhost:8080", "http://localhost:8080", 8080) is None
        True
        >>> policy.refusal("127.0.0.1:8080", "http://evil.example", 8080)
        "Origin 'http://evil.example' is not this page's"
    """

    host: str
    allow_hosts: tuple[str, ...] = ()
    allow_origins: tuple[str, ...] = ()
    _hosts: tuple[tuple[str, int | None], ...] = field(init=False, repr=False)
    _origins: tuple[str, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:  # parsed once, so a bad entry fails before serving
        hosts = tuple(split_host(h, "--allow-host") for h in self.allow_hosts)
        object.__setattr__(self, "_hosts", hosts)
        object.__setattr__(self, "_origins", tuple(_origin(o) for o in self.allow_origins))

    def host_allowed(self, name: str, port: int | None, bound_port: int) -> bool:
        """Whether a ``Host`` header naming ``name:port`` (None: the default, 80) reaches
        the page served on ``bound_port``."""
        for allowed, allowed_port in self._hosts:
            if name == allowed and allowed_port in (None, port or 80):
                return True
        if (port or 80) != bound_port:
            return False
        bound = self.host.strip("[]").lower()
        if bound in LOOPBACK_NAMES:
            return name in LOOPBACK_NAMES
        if bound in WILDCARD_HOSTS:
            return name in LOOPBACK_NAMES or _is_ip(name)
        return name == bound

    def refusal(self, host: str | None, origin: str | None, bound_port: int) -> str | None:
        """Why a request with these ``Host`` and ``Origin`` headers (None: absent), arriving
        on ``bound_port``, is refused; None when it is answered."""
        if host is None:
            return "no Host header"
        try:
            name, port = split_host(host)
        except InputError:
            return f"malformed Host {host!r}"
        if not self.host_allowed(name, port, bound_port):
            return f"Host {host!r} is not this viewer's address (ovmap-view --allow-host)"
        if origin is None:
            return None
        own = {f"http://{host}".lower(), f"https://{host}".lower()}
        try:
            given = _origin(origin)
        except InputError:
            return f"Origin {origin!r} is not this page's"
        if given in own or given in self._origins:
            return None
        return f"Origin {origin!r} is not this page's"


def _origin(value: str) -> str:
    """An ``Origin`` (``scheme://name[:port]``) lower-cased, without a trailing slash.

    Raises:
        InputError: ``value`` is not of that form.
    """
    parts = urlsplit(value.strip())
    if (
        parts.scheme not in ("http", "https")
        or not parts.netloc
        or parts.path not in ("", "/")
        or parts.query
        or parts.fragment
        or "@" in parts.netloc
    ):
        raise InputError(f"an origin must be http(s)://NAME[:PORT]; got {value!r}")
    return f"{parts.scheme}://{parts.netloc}".lower()


def check_exposure(host: str, public: bool) -> None:
    """Refuses to bind an address other than loopback unless asked for with ``public``.

    Raises:
        InputError: ``host`` is not a loopback address and ``public`` is false.
    """
    if not public and not is_loopback(host):
        raise InputError(
            f"--host {host} would serve the page, which has no password, to every machine "
            "that can reach this one; add --public if that is meant (or keep --host "
            "127.0.0.1 and reach it with ssh -L 8080:localhost:8080)"
        )


def check_port_free(host: str, port: int) -> None:
    """Binds ``host:port`` once and lets it go, as the server will bind it (every address
    ``host`` resolves to, ``SO_REUSEADDR`` as asyncio sets it): a taken port is said here
    instead of the server moving to the next one. Port 0 checks the address alone.

    Raises:
        InputError: the port is taken, or the address cannot be bound here.
    """
    try:
        infos = socket.getaddrinfo(
            host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )
    except socket.gaierror as exc:
        raise InputError(f"cannot serve on {host}: {exc.strerror or exc}") from exc
    for family, kind, proto, _, address in infos:
        with socket.socket(family, kind, proto) as sock:
            if os.name == "posix":
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6 and hasattr(socket, "IPPROTO_IPV6"):
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            try:
                sock.bind(address)
            except OSError as exc:
                why = exc.strerror or str(exc)
                if exc.errno == errno.EADDRINUSE:
                    raise InputError(
                        f"port {port} on {host} is taken ({why}); stop what listens there or "
                        "pick another with --port (0 = any free port)"
                    ) from exc
                raise InputError(f"cannot serve on {host}:{port}: {why}") from exc


_SERVE_LOCK = threading.Lock()


class _GuardedServe:
    """``AccessPolicy`` in front of the websocket server viser starts.

    viser offers no hook of its own: ``ViserServer.__init__`` starts its server with
    ``websockets.asyncio.server.serve(handler, host, port, process_request=<its file
    server>, ...)``, and websockets' documented ``process_request`` hook, called with every
    request before the page is sent or the websocket handshake answered, is where a request is
    refused. While a ``ViserServer`` is built under ``install()``, ``serve`` is replaced by a
    wrapper that puts ``check`` before viser's own ``process_request``; calls not made by
    viser pass through untouched. If viser stops starting its server that way (an upgrade),
    the wrapper is never called, ``installed`` stays false and ``Viewer`` refuses to start;
    ``tests/view/test_viewer_security.py`` fails as well.

    viser moves to the next port when one is taken (and never returns at 65535); a retry
    binds 127.0.0.1 on a free port instead, refusing every request, so the start returns and
    ``Viewer`` stops the server and says the port was taken (``moved``).
    """

    def __init__(self, policy: AccessPolicy, port: int):
        self.policy = policy
        self.port = port
        self.installed = False
        self.moved = False
        self.serving = None  # the websockets server object viser runs

    @contextlib.contextmanager
    def install(self):
        import websockets.asyncio.server as ws_server

        original = ws_server.serve

        def serve(handler, host=None, port=None, *args, **kwargs):
            if not getattr(handler, "__module__", "").startswith("viser"):
                return original(handler, host, port, *args, **kwargs)
            if self.installed:  # viser's retry on the next port: ours was taken
                self.moved, host, port = True, "127.0.0.1", 0
            else:
                port = self.port  # the port asked for, whatever viser's environment says
            self.installed = True
            kwargs["process_request"] = self._chain(kwargs.get("process_request"))
            self.serving = original(handler, host, port, *args, **kwargs)
            return self.serving

        with _SERVE_LOCK:
            ws_server.serve = serve
            try:
                yield self
            finally:
                ws_server.serve = original

    def _chain(self, inner):
        def process_request(connection, request):
            why = self.check(connection, request)
            if why is not None:
                log.warning("refused a request from %s: %s", connection.remote_address, why)
                return connection.respond(http.HTTPStatus.FORBIDDEN, f"ovmap-view: {why}\n")
            return None if inner is None else inner(connection, request)

        return process_request

    def check(self, connection, request) -> str | None:
        """Why ``request`` is refused, or None."""
        if self.moved:
            return "the viewer could not bind its port"
        hosts = request.headers.get_all("Host")
        origins = request.headers.get_all("Origin")
        if len(hosts) > 1 or len(origins) > 1:
            return "more than one Host or Origin header"
        bound_port = int(connection.local_address[1])
        return self.policy.refusal(
            hosts[0] if hosts else None, origins[0] if origins else None, bound_port
        )

    def bound_port(self) -> int | None:
        """The port the server listens on (the one the OS chose for port 0), or None."""
        server = getattr(self.serving, "server", None)
        sockets = getattr(server, "sockets", None) or ()
        return int(sockets[0].getsockname()[1]) if sockets else None


def _swatch_md(colour, text: str) -> str:
    if colour is None:
        return text
    r, g, b = colour
    return f'<span style="color:rgb({r},{g},{b})">■</span> {text}'


def _start_server(host: str, port: int, policy: AccessPolicy):
    """A viser server on ``host:port`` behind ``policy``, and the port it listens on.

    Raises:
        InputError: the port was taken as the server started.
        OvmapError: ``policy`` could not be put in front of the server.
    """
    viser = require("viser", "ovmap-view")
    guard = _GuardedServe(policy, port)
    with guard.install():
        server = viser.ViserServer(host=host, port=port, verbose=False)
    bound = guard.bound_port()
    if not guard.installed or bound is None:
        server.stop()
        raise OvmapError(
            f"cannot check the Host and Origin of requests to viser {viser.__version__}'s "
            "server (it no longer starts through websockets.asyncio.server.serve): refusing "
            "to serve the page unprotected"
        )
    if guard.moved:
        server.stop()
        raise InputError(
            f"port {port} on {host} is taken (bound by another program as the viewer "
            "started); pick another with --port (0 = any free port)"
        )
    return server, bound


class Viewer:
    """``ovmap-view``'s server: one page for the maps of a ``ViewSource``.

    The page has no password: it is served on loopback unless ``public`` is given, and it
    answers only requests whose ``Host`` and ``Origin`` are its own (``AccessPolicy``; a
    request without ``Origin``, which only non-browser clients send, is answered).

    Args:
        source: the maps to show.
        host: address to bind (default localhost only).
        port: port to bind (0 = a free one; ``port`` then tells which).
        point_size: initial point size, metres.
        top_k: hits per query.
        poll_s: seconds between checks of a followed live snapshot.
        public: allow a ``host`` other than loopback (the page is then reachable, without a
            password, by every machine that can reach this one).
        allow_hosts: further ``Host`` header values to answer (a reverse proxy's name).
        allow_origins: further ``Origin`` values to answer (a reverse proxy's page).

    Raises:
        InputError: ``host`` is not loopback and ``public`` is false; the port is taken; the
            address cannot be bound; an ``allow_hosts`` / ``allow_origins`` entry is malformed.
        OvmapError: the request check cannot be put in front of viser's server (the page is
            then not served at all).
    """

    def __init__(
        self,
        source: ViewSource,
        host: str = "127.0.0.1",
        port: int = 8080,
        point_size: float = 0.02,
        top_k: int = 5,
        poll_s: float = 1.0,
        *,
        public: bool = False,
        allow_hosts: Sequence[str] = (),
        allow_origins: Sequence[str] = (),
    ):
        check_exposure(host, public)
        policy = AccessPolicy(host, tuple(allow_hosts), tuple(allow_origins))
        check_port_free(host, port)
        self.source = source
        self.top_k = top_k
        self.poll_s = poll_s
        self.server, self._port = _start_server(host, port, policy)
        self.server.scene.set_up_direction("+z")
        self.view: ViewData | None = None
        self.file: Path | None = None
        self.selected: int = -1
        self.hits: list[int] = []
        self._stamp = None
        self.load_error: str | None = None  # why the map last asked for could not be shown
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
        return self._port

    @property
    def url(self) -> str:
        """The page's address."""
        return f"http://{self.server.get_host()}:{self.port}/"

    def _build_gui(self, point_size: float) -> None:
        gui = self.server.gui
        self.title = gui.add_markdown("**ovmap-view**")
        names = [f.stem if f.name != LATEST else "live" for f in self.source.files]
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
            if f.stem == name or (name == "live" and f.name == LATEST):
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
            except OvmapError as exc:  # a refused config (data, never code) included
                self.load_error = str(exc)
                log.warning("cannot show %s: %s", file, exc)
                self.note.content = f"cannot show `{file}`: {exc}"
                return
            self.load_error = None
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
        if pts.shape[0] == 0:  # an empty cloud: viser's default camera
            return
        lo, hi = pts.min(0), pts.max(0)
        centre = (lo + hi) / 2
        extent = float(np.linalg.norm(hi - lo))
        eye = centre + np.array([-0.3, -0.55, 0.95]) * extent  # above one corner, looking in
        self.server.initial_camera.position = tuple(float(x) for x in eye)
        self.server.initial_camera.look_at = tuple(float(x) for x in centre)

    def _texts(self) -> None:
        view = self.view
        imap = view.imap
        count = f"{imap.num_instances} instances" if imap.num_instances else NO_INSTANCES
        lines = [f"**{imap.scene_name}**: {count}, {imap.points.shape[0]} points"]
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
            if imap.num_instances == 0:
                self.answer.content = f"**{text!r}**: {NO_INSTANCES} in this map"
                self.hits = []
                self.refresh()
                return []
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
