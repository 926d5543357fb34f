"""The viser web app that replays recorded HyPlan episodes (DESIGN.md, "viewer/").

It reads MCAP files only (through :mod:`hyplan.recording`) and shows, per decision: a
top-down 3D scene (road, sidewalks, parked cars, the ego, pedestrians, their predicted
paths, the planned ego path and the sensor's visibility fan with lines of sight), the
intention image (paper Sec. III, step 3), the reward components and events, and the
IS-DESPOT* belief tree of the decision (paper Sec. IV) laid out by depth and branch order,
coloured by bound gap U - L, value or HyPlan's confidence phi, with the chosen action path
highlighted and pruned / blocked / closed-by-confidence nodes marked, and a legend of every
colour and mark. A large tree is drawn collapsed (:func:`viewer.tree_view.plan_drawing`:
below a depth limit, and only the heaviest children above it); clicking a node selects it,
shows its values (L, U and, where recorded, L_tr, phi, mu_cal, sd_cal) and expands it.
The control panel is docked to the right, beside the scene, not over it; an episode
without trees or images (reactive and learner agents) shows no tree or image panel.

Responsiveness: the static scene is built once per episode; a step only touches the
handles that change (ego and agent poses, paths, image, text, tree); playback runs in a
background thread that moves the timeline slider, so the browser's slider and the player
drive the same code path. All server-side handles are attributes of :class:`ViewerApp`
so tests can drive the app without a browser.

The app owns the server, the handles and playback; what it draws comes from
:mod:`viewer.scene_view` (the road scene), :mod:`viewer.tree_view` (the belief tree) and
:mod:`viewer.panels` (the side panels' text).
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import viser

from hyplan.recording import Episode, read_episode
from viewer import geometry as geo
from viewer import legend, panels
from viewer import scene_view as sv
from viewer import tree_view as tv
from viewer.catalog import ALL, OUTCOME_FILTERS, Catalog, EpisodeEntry
from viewer.tree_view import COLOR_MODES

log = logging.getLogger(__name__)

NO_EPISODE = "(no episode matches)"

_IMAGE_UPSCALE = 3  # nearest-neighbour: the 84 px image stays crisp in the panel
PANEL_WIDTH_PX = 380  # the docked control panel; the scene's canvas gets the rest
_TREE_KEYS = ("tree_nodes", "tree_edges", "tree_chosen", "tree_pruned", "tree_blocked",
              "tree_confidence", "tree_collapsed", "tree_selected")


class ViewerError(ValueError):
    """A bad host or port for the viewer; the message names it and says what to do."""


def check_address(host: str, port: int) -> list[str]:
    """The addresses ``host`` resolves to, once it is known that this machine can listen
    on them and ``port`` is a TCP port (0: any free one).

    viser's server thread tries ports one after another and dies on an address it cannot
    bind (an unknown host, another machine's address, a port past 65535), leaving its
    constructor waiting forever: these are checked here first.

    Raises:
        ViewerError: naming the host or port and what to give instead.
    """
    if not 0 <= int(port) <= 65535:
        raise ViewerError(f"--port {port}: a TCP port is 0-65535 (0: any free port)")
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise ViewerError(f"--host {host}: cannot resolve it ({e}); give an address of "
                          "this machine, e.g. 127.0.0.1 (local only) or 0.0.0.0") from None
    addresses = sorted({str(info[4][0]) for info in infos})
    for family, *_rest, sockaddr in infos:
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind((sockaddr[0], 0, *sockaddr[2:]))
            except OSError as e:
                raise ViewerError(
                    f"--host {host}: cannot listen on {sockaddr[0]} ({e.strerror or e}); "
                    "give an address of this machine, e.g. 127.0.0.1 or 0.0.0.0") from None
    return addresses


def is_loopback(addresses: list[str]) -> bool:
    """Whether every address is a loopback one (only this machine can connect)."""
    return all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addresses)


class ViewerApp:
    """A running replay server; see the module docstring.

    Args:
        source: a ``.mcap`` episode file or a run folder of them.
        host: interface to bind (127.0.0.1: local only, by default).
        port: first port to try; viser moves on to the next free one (:attr:`port` is
            the one it got, :attr:`requested_port` the one asked for).
        catalog: the source's episodes, when the caller has scanned it already.

    Raises:
        ViewerError: a host or port it cannot listen on (:func:`check_address`).
    """

    def __init__(self, source: str | Path, host: str = "127.0.0.1", port: int = 8080,
                 catalog: Catalog | None = None) -> None:  # fmt: skip
        check_address(host, port)  # before viser: its thread would die and leave us waiting
        self.source = Path(source)
        self._lock = threading.RLock()  # one load / render at a time, from any thread
        self._playing = threading.Event()
        self._stopped = threading.Event()
        self.episode: Episode | None = None
        self.entry: EpisodeEntry | None = None
        self.step = 0
        self.tree: dict[str, np.ndarray] | None = None
        self.tree_drawing: tv.TreeDrawing | None = None
        self.tree_positions: np.ndarray = np.zeros((0, 3))  # [n, 3], NaN: not drawn
        self.tree_expanded: set[int] = set()  # nodes the user opened / closed, this step
        self.tree_collapsed: set[int] = set()
        self.selected_node: int | None = None
        self.current_image: np.ndarray | None = None
        self.last_load_s = float("nan")
        self.n_clients_seen = 0
        self._exo_handles: list[viser.BoxHandle] = []
        self._scene_handles: dict[str, Any] = {}
        self._tree_box: tv.TreeBox = (0.0, 0.0, 40.0, tv.TREE_HEIGHT_M)
        self._view: sv.View = ((0.0, 0.0, 0.0), 50.0, 50.0)  # look-at point, width, height
        self._aimed: dict[int, float] = {}  # client id -> the canvas aspect it was aimed for
        self.has_tree = False  # whether the loaded episode records any tree
        self._has_paths = False  # ... any predicted / planned paths
        self._legend_kinds: list[str] = list(geo.KIND_NAMES_DEFAULT)

        self.server = viser.ViserServer(host=host, port=port, label="HyPlan replay",
                                        verbose=False)
        self.requested_port = port
        self.host = self.server.get_host()
        self.port = self.server.get_port()  # read back: viser skips a taken port
        self.server.on_client_connect(self._on_connect)
        # Flat, even light: the benchmark is 2D, and unlit colours keep the map legible
        # (the default environment map washes the road and the tree's colour scale out).
        self.server.scene.configure_environment_map(None)
        self.server.scene.configure_default_lights(enabled=False)
        self.server.scene.add_light_ambient("/light", intensity=3.0)
        # Docked, the panel takes its own column and the canvas the rest: floating, it
        # covers the right part of the scene.
        self.server.gui.main_panel.dock_right()
        self.server.gui.main_panel.set_width(PANEL_WIDTH_PX)
        self.catalog = catalog if catalog is not None else Catalog.scan(self.source)
        self._build_gui()
        self._refresh_episode_list()
        self._player = threading.Thread(target=self._play_loop, name="hyplan-viewer-player",
                                        daemon=True)
        self._player.start()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    @property
    def ego_handle(self) -> viser.BoxHandle | None:
        """The ego's box (pose = the current step's ego pose); None before a load."""
        return self._scene_handles.get("ego")

    @property
    def exo_handles(self) -> list[viser.BoxHandle]:
        """One box per exo agent slot of the loaded episode."""
        return list(self._exo_handles)

    def scene_handle(self, key: str) -> Any:
        """A scene handle by key ("fan", "pred", "plan", "sight", "tree_nodes", ...)."""
        return self._scene_handles.get(key)

    # --- GUI ---

    def _build_gui(self) -> None:
        gui = self.server.gui
        # A single file needs no list: fold it away so the image fits on the first screen.
        single = len(self.catalog.entries) <= 1 and not self.catalog.problems
        with gui.add_folder("Episodes", expand_by_default=not single):
            methods = [ALL, *self.catalog.methods]
            scenarios = [ALL, *self.catalog.scenarios]
            self.filter_method = gui.add_dropdown("Method", methods, initial_value=ALL)
            self.filter_scenario = gui.add_dropdown("Scenario", scenarios, initial_value=ALL)
            self.filter_outcome = gui.add_dropdown("Outcome", OUTCOME_FILTERS,
                                                   initial_value=ALL)
            self.episode_dropdown = gui.add_dropdown("Episode", [NO_EPISODE])
            self.list_markdown = gui.add_markdown("")
            self.rescan_button = gui.add_button("Rescan folder")
            self.problems_markdown = gui.add_markdown("")
        with gui.add_folder("Playback"):
            self.slider = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0)
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.pause_button = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.back_button = gui.add_button("Step back", icon=viser.Icon.PLAYER_TRACK_PREV)
            self.next_button = gui.add_button("Step forward",
                                              icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.speed = gui.add_slider("Speed (x)", min=0.25, max=8.0, step=0.25,
                                        initial_value=1.0)
            self.follow = gui.add_checkbox("Camera follows ego", initial_value=False)
        with gui.add_folder("Intention image") as self.image_folder:
            self.image_handle = gui.add_image(
                np.zeros((84 * _IMAGE_UPSCALE, 84 * _IMAGE_UPSCALE, 3), np.uint8),
                label="intention image", format="png")
        with gui.add_folder("Step"):
            self.step_markdown = gui.add_markdown("No episode loaded.")
        with gui.add_folder("Scene", expand_by_default=False):
            self.scene_markdown = gui.add_markdown("No episode loaded.")
        with gui.add_folder("Belief tree") as self.tree_folder:
            self.tree_color = gui.add_dropdown("Colour", COLOR_MODES,
                                               initial_value=COLOR_MODES[0])
            self.open_depth = gui.add_slider("Open depth", min=0, max=12, step=1,
                                             initial_value=tv.DEFAULT_OPEN_DEPTH)
            self.max_children = gui.add_slider("Children shown", min=1, max=32, step=1,
                                               initial_value=tv.DEFAULT_MAX_CHILDREN)
            self.node_input = gui.add_number("Node", 0, min=0, max=0, step=1)
            self.expand_button = gui.add_button("Expand node", icon=viser.Icon.PLUS)
            self.collapse_button = gui.add_button("Collapse node", icon=viser.Icon.MINUS)
            self.reset_tree_button = gui.add_button("Reset tree view")
            self.tree_stats_markdown = gui.add_markdown("")
            self.node_markdown = gui.add_markdown("No tree at this step.")
        with gui.add_folder("Legend"):
            self.legend_html = gui.add_html(legend.legend_html(legend.legend_entries()))

        for handle in (self.filter_method, self.filter_scenario, self.filter_outcome):
            handle.on_update(lambda _e: self._refresh_episode_list())
        self.episode_dropdown.on_update(lambda _e: self._on_episode_chosen())
        self.rescan_button.on_click(lambda _e: self.rescan())
        self.slider.on_update(lambda _e: self._render(int(self.slider.value)))
        self.play_button.on_click(lambda _e: self.play())
        self.pause_button.on_click(lambda _e: self.pause())
        self.back_button.on_click(lambda _e: self.step_by(-1))
        self.next_button.on_click(lambda _e: self.step_by(1))
        self.tree_color.on_update(lambda _e: self._on_color_mode())
        self.open_depth.on_update(lambda _e: self._redraw_tree())
        self.max_children.on_update(lambda _e: self._redraw_tree())
        self.node_input.on_update(lambda _e: self.select_node(int(self.node_input.value)))
        self.expand_button.on_click(lambda _e: self.expand_node(self.selected_node))
        self.collapse_button.on_click(lambda _e: self.collapse_node(self.selected_node))
        self.reset_tree_button.on_click(lambda _e: self.reset_tree_view())

    def _on_connect(self, client: viser.ClientHandle) -> None:
        self.n_clients_seen += 1
        client.camera.on_update(self._on_camera)
        self._aim_camera(client)

    # --- episode list ---

    def visible_entries(self) -> list[EpisodeEntry]:
        """Entries that pass the current filters."""
        return self.catalog.filter(str(self.filter_method.value),
                                   str(self.filter_scenario.value),
                                   str(self.filter_outcome.value))

    def _refresh_episode_list(self) -> None:
        entries = self.visible_entries()
        self.list_markdown.content = (
            f"{len(entries)} of {len(self.catalog.entries)} episodes in `{self.source.name}`")
        self.problems_markdown.content = panels.problems_text(self.catalog.problems)
        labels = [e.label for e in entries] or [NO_EPISODE]
        # Assigning options picks the first one when the current episode is filtered out,
        # which loads it through the dropdown's callback.
        self.episode_dropdown.options = labels
        if self.episode is None and labels[0] != NO_EPISODE:
            self._on_episode_chosen()

    def rescan(self) -> None:
        """Read the source again (a run that is still writing adds files)."""
        with self._lock:
            self.catalog = Catalog.scan(self.source)
            self.filter_method.options = [ALL, *self.catalog.methods]
            self.filter_scenario.options = [ALL, *self.catalog.scenarios]
            self._refresh_episode_list()

    def _on_episode_chosen(self) -> None:
        entry = self.catalog.by_label(str(self.episode_dropdown.value))
        if entry is not None and entry != self.entry:
            self.load(entry)

    # --- loading ---

    def load(self, entry: EpisodeEntry | str | Path) -> bool:
        """Read an episode and build its scene; False (and a message) when it fails."""
        path = entry.path if isinstance(entry, EpisodeEntry) else Path(entry)
        t0 = time.perf_counter()
        with self._lock:
            self.pause()
            try:
                ep = read_episode(path)
            except Exception as err:  # a file changed since the scan must not kill the app
                log.warning("cannot load %s: %s", path, err)
                self.step_markdown.content = f"**Cannot load `{path.name}`:** {err}"
                return False
            self.episode = ep
            self.entry = entry if isinstance(entry, EpisodeEntry) else None
            self.tree = None
            self.selected_node = None
            self.tree_expanded.clear()
            self.tree_collapsed.clear()
            self._build_static(ep)
            n = len(ep.steps)
            self.step = -1
            self.slider.max = max(n - 1, 1)
            self.slider.disabled = n <= 1
            if int(self.slider.value) == 0:
                self._render(0)
            else:
                self.slider.value = 0  # renders step 0 through the callback
            if self.entry is not None and self.episode_dropdown.value != self.entry.label:
                self.episode_dropdown.value = self.entry.label
        self.last_load_s = time.perf_counter() - t0
        log.info("loaded %s (%d steps) in %.2f s", path.name, len(ep.steps), self.last_load_s)
        return True

    def _build_static(self, ep: Episode) -> None:
        """Layout meshes, route, goal, ego, agent boxes and the tree region: once per episode."""
        scene = self.server.scene
        # Children (the fan under the ego) before parents: removing a parent removes them.
        for handle in reversed(list(self._scene_handles.values())):
            handle.remove()
        self._scene_handles.clear()
        for handle in self._exo_handles:
            handle.remove()
        self._exo_handles = []

        layout = ep.layout
        self.scene_markdown.content = panels.scene_text(ep)
        if layout is not None:
            sv.add_layout(scene, layout, self._scene_handles)
        (xmin, ymin), (xmax, ymax) = sv.scene_bounds(ep.steps, layout)
        # The ego's size: recorded, or the reader's default for files without it.
        sv.add_ego(scene, ep.ego_size, ep.meta, self._scene_handles)
        sv.add_exo_boxes(scene, ep, self._exo_handles)  # recorded kinds and sizes

        # Panels for what the episode has: reactive agents record neither trees nor
        # images, learners no trees.
        self.has_tree = bool(ep.tree_indices)
        self._has_paths = bool(ep.path_indices)
        self.tree_folder.visible = self.has_tree
        self.image_folder.visible = bool(ep.image_indices)
        kinds = [k.removeprefix("layout/") for k in self._scene_handles
                 if k.startswith("layout/")]
        self._legend_kinds = kinds or list(geo.KIND_NAMES_DEFAULT)
        self._update_legend()

        bottom = ymin
        if self.has_tree:
            # The tree gets its own region below the road so it never hides the traffic;
            # it scales with the layout so it stays readable in the same view.
            width = float(np.clip(0.6 * (xmax - xmin), 30.0, 150.0))
            height = float(np.clip(0.3 * (xmax - xmin), 20.0, 60.0))
            y_top = ymin - tv.TREE_GAP_M
            self._tree_box = (float(xmin), y_top - height, width, height)
            self._scene_handles["tree_label"] = scene.add_label(
                "/tree/label", "belief tree: depth →, branch order ↓ (click a node)",
                position=(float(xmin), y_top + 1.5, tv.TREE_Z_M))
            bottom = y_top - height
        cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymax + bottom)
        self._view = ((float(cx), float(cy), 0.0), float(max(xmax - xmin, 20.0)),
                      float(max(ymax - bottom, 20.0)))
        self.server.initial_camera.position = sv.camera_position(self._view)
        self.server.initial_camera.look_at = self._view[0]
        for client in self.server.get_clients().values():
            self._aim_camera(client)

    def _aim_camera(self, client: viser.ClientHandle) -> None:
        """Frame the episode's scene and tree in the client's canvas (its aspect if known)."""
        cam = client.camera
        try:
            aspect, fov = cam.aspect, cam.fov
        except AssertionError:  # the browser has not reported its canvas yet
            aspect, fov = sv.DEFAULT_ASPECT, sv.DEFAULT_FOV_RAD
        else:
            self._aimed[client.client_id] = aspect
        with client.atomic():
            cam.position = sv.camera_position(self._view, aspect, fov)
            cam.look_at = self._view[0]

    def _on_camera(self, cam: viser.CameraHandle) -> None:
        # Camera reports carry the canvas size, which settles only after the page lays out
        # (the docked panel takes its column): aim again whenever the aspect changes.
        aimed = self._aimed.get(cam.client.client_id)
        if aimed is None or abs(cam.aspect - aimed) > 0.01 * aimed:
            with self._lock:
                self._aim_camera(cam.client)

    # --- playback ---

    @property
    def n_steps(self) -> int:
        return 0 if self.episode is None else len(self.episode.steps)

    def set_step(self, i: int) -> None:
        """Show decision ``i`` (clamped to the episode)."""
        if self.n_steps == 0:
            return
        i = int(np.clip(i, 0, self.n_steps - 1))
        if int(self.slider.value) != i:
            self.slider.value = i  # renders through the slider's callback
        elif i != self.step:
            self._render(i)

    def step_by(self, delta: int) -> None:
        self.pause()
        self.set_step(self.step + delta)

    def play(self) -> None:
        """Start playback from the current step (from the start when at the end)."""
        if self.n_steps == 0:
            return
        if self.step >= self.n_steps - 1:
            self.set_step(0)
        self._playing.set()

    def pause(self) -> None:
        """Stop playback; once this returns no further step is taken (a tick checks the
        flag under the same lock)."""
        with self._lock:
            self._playing.clear()

    @property
    def playing(self) -> bool:
        return self._playing.is_set()

    def _play_loop(self) -> None:
        while not self._stopped.is_set():
            if not self._playing.wait(timeout=0.2):
                continue
            t0 = time.perf_counter()
            ep = self.episode
            dt_s = float(ep.meta.get("dt_s", 0.25)) if ep is not None else 0.25
            period = dt_s / max(float(self.speed.value), 1e-3)
            with self._lock:
                if not self._playing.is_set():
                    continue
                if self.step >= self.n_steps - 1:
                    self._playing.clear()
                    continue
                self.set_step(self.step + 1)
            # Sleep the rest of the period; a slow render just plays slower, never queues.
            self._stopped.wait(max(period - (time.perf_counter() - t0), 0.0))

    # --- rendering a step ---

    def _render(self, i: int) -> None:
        with self._lock:
            ep = self.episode
            if ep is None or not 0 <= i < len(ep.steps) or i == self.step:
                return
            self.step = i
            try:
                index = int(ep.steps.index[i])
                self._render_agents(ep, i, index)
                self._render_image(ep, index)
                self.step_markdown.content = panels.step_text(ep, i)
                self._render_tree()
            except Exception as err:  # one damaged step must not stop the replay
                log.exception("rendering step %d of %s failed", i, ep.path.name)
                self.step_markdown.content = f"**Step {i} could not be drawn:** {err}"
            if self.follow.value:
                for client in self.server.get_clients().values():
                    x, y = float(ep.steps.ego["x"][i]), float(ep.steps.ego["y"][i])
                    with client.atomic():
                        client.camera.look_at = (x, y, 0.0)
                        client.camera.position = (x, y - 10.0, 40.0)

    def _render_agents(self, ep: Episode, i: int, index: int) -> None:
        steps, h = ep.steps, self._scene_handles
        ex, ey = float(steps.ego["x"][i]), float(steps.ego["y"][i])
        eyaw = float(np.nan_to_num(steps.ego["yaw"][i]))
        with self.server.atomic():
            h["ego"].position = (ex, ey, 0.75)
            h["ego"].wxyz = geo.yaw_to_wxyz(eyaw)
            sight = []
            for j, box in enumerate(self._exo_handles):
                x, y = steps.exo["x"][i, j], steps.exo["y"][i, j]
                present = bool(steps.exo["present"][i, j]) and np.isfinite([x, y]).all()
                box.visible = present
                if not present:
                    continue
                visible = bool(steps.exo["visible"][i, j])
                box.position = (float(x), float(y), float(box.dimensions[2]) / 2)
                box.wxyz = geo.yaw_to_wxyz(float(np.nan_to_num(steps.exo["yaw"][i, j])))
                # Hidden agents stay drawn, faded: the occlusion is the point of the scene.
                box.color = sv.EXO_RGB if visible else sv.EXO_HIDDEN_RGB
                box.opacity = 1.0 if visible else 0.35
                if visible:
                    sight.append([[ex, ey, 1.0], [float(x), float(y), 1.0]])
            self._set_lines("sight", "/sight", np.array(sight, dtype=np.float32).reshape(-1, 2, 3),
                            sv.SIGHT_RGB, 1.5)
            paths = ep.paths(index) or {}
            self._set_lines("pred", "/paths/predicted", sv.predicted_segments(paths),
                            sv.PRED_RGB, 3.0)
            self._set_lines("plan", "/paths/planned", sv.planned_segments(paths),
                            sv.PLAN_RGB, 4.0)

    def _set_lines(self, key: str, name: str, segments: np.ndarray,
                   rgb: tuple[int, int, int], thickness: float) -> None:
        """Replace a line-segment node (its size changes from step to step), or drop it.

        ``thickness`` is in screen pixels, so thin paths stay visible when zoomed out.
        """
        old = self._scene_handles.pop(key, None)
        if len(segments) == 0:
            if old is not None:
                old.remove()
            return
        # Adding under the same name replaces the node in place on the client.
        self._scene_handles[key] = self.server.scene.add_line_segments(
            name, segments.astype(np.float32), rgb, thickness=thickness,
            thickness_units="screen")

    def _render_image(self, ep: Episode, index: int) -> None:
        img = ep.image(index)
        self.current_image = img
        if img is None:
            img = np.full((84, 84, 3), 40, np.uint8)
        big = np.repeat(np.repeat(img, _IMAGE_UPSCALE, axis=0), _IMAGE_UPSCALE, axis=1)
        self.image_handle.image = big

    # --- legend ---

    def legend_entries(self) -> list[legend.LegendEntry]:
        """The legend's rows for the loaded episode and the tree's colour mode."""
        return legend.legend_entries(self._legend_kinds, self.has_tree,
                                     str(self.tree_color.value), self._has_paths)

    def _update_legend(self) -> None:
        self.legend_html.content = legend.legend_html(self.legend_entries())

    # --- belief tree ---

    def _render_tree(self) -> None:
        """Draw the current step's tree (decoded afresh: trees differ at every decision).

        A new step starts from the collapse rule (node ids mean other nodes in another
        tree); a selected node that the new tree has stays selected, and drawn.
        """
        with self._lock:
            ep = self.episode
            tree = None
            if ep is not None and 0 <= self.step < len(ep.steps):
                tree = ep.tree(int(ep.steps.index[self.step]))
            if tree is not None and "parent" not in tree:
                tree = None
            self.tree = tree
            self.tree_expanded.clear()
            self.tree_collapsed.clear()
            keep = self.selected_node if self.selected_node is not None else 0
            self.selected_node = None
            if tree is None:
                self._clear_tree()
                self.node_markdown.content = "No tree at this step."
                self.tree_stats_markdown.content = ""
                return
            n = len(np.asarray(tree["parent"]).reshape(-1))
            self.node_input.max = max(n - 1, 0)
            self._draw_tree(tree)
            self.select_node(min(keep, n - 1))  # reveals it if the rule hides it

    def _clear_tree(self) -> None:
        for key in _TREE_KEYS:
            old = self._scene_handles.pop(key, None)
            if old is not None:
                old.remove()
        self.tree_drawing = None
        self.tree_positions = np.zeros((0, 3))

    def _redraw_tree(self) -> None:
        """Draw the current tree again (depth limit, expansion or colour changed)."""
        with self._lock:
            if self.tree is None:
                return
            node = self.selected_node
            self._draw_tree(self.tree)
            self.selected_node = None
            if node is not None:
                drawing = self.tree_drawing
                if drawing is not None and drawing.row(node) is None:
                    # Collapsed away: select its nearest drawn ancestor instead.
                    node = next((a for a in tv.ancestors(self.tree["parent"], node)
                                 if drawing.row(a) is not None), 0)
                self.select_node(node)

    def _on_color_mode(self) -> None:
        self._update_legend()
        self._redraw_tree()

    def _draw_tree(self, tree: dict[str, np.ndarray]) -> None:
        self._clear_tree()
        drawing = tv.plan_drawing(tree, int(self.open_depth.value), int(self.max_children.value),
                                  self.tree_expanded, self.tree_collapsed)
        self.tree_drawing = drawing
        lay, m = drawing.layout, drawing.m
        pos, side = tv.node_positions(lay, self._tree_box)
        self.tree_positions = np.full((drawing.n, 3), np.nan)
        self.tree_positions[drawing.nodes] = pos
        colors = tv.node_colors(tree, drawing.n, str(self.tree_color.value))[drawing.nodes]
        scene, h = self.server.scene, self._scene_handles
        h["tree_nodes"] = nodes = scene.add_batched_meshes_simple(
            "/tree/nodes", tv.node_quad(side), tv.NODE_FACES,
            batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (m, 1)),
            batched_positions=pos.astype(np.float32), batched_colors=colors,
            side="double", cast_shadow=False, receive_shadow=False, lod="off")
        nodes.on_click(self._on_tree_click)
        self._set_lines("tree_edges", "/tree/edges", tv.edge_segments(lay, pos), tv.EDGE_RGB,
                        1.5)
        self._set_lines("tree_chosen", "/tree/chosen", tv.chosen_segments(tree, drawing, pos),
                        tv.CHOSEN_RGB, 4.0)
        self._set_lines("tree_pruned", "/tree/pruned",
                        tv.pruned_segments(tree, drawing, pos, side), tv.PRUNED_RGB, 2.0)
        self._set_lines("tree_blocked", "/tree/blocked",
                        tv.blocked_segments(tree, drawing, pos, side), tv.BLOCKED_RGB, 2.0)
        self._set_lines("tree_confidence", "/tree/confidence",
                        tv.confidence_segments(tree, drawing, pos, side), tv.CONFIDENCE_RGB,
                        2.5)
        self._set_lines("tree_collapsed", "/tree/collapsed",
                        tv.collapsed_segments(drawing, pos, side), tv.COLLAPSED_RGB, 2.0)
        n_conf = int(tv.flag(tree, "closed_by_confidence", drawing.n).sum())
        conf = f" · {n_conf} closed by confidence" if "closed_by_confidence" in tree else ""
        self.tree_stats_markdown.content = (
            f"{m} of {drawing.n} nodes drawn (depth ≤ {int(lay.depth.max(initial=0))}){conf}")

    def _on_tree_click(self, event: viser.SceneNodePointerEvent[Any]) -> None:
        node = None
        drawing = self.tree_drawing
        if event.instance_index is not None and drawing is not None \
                and 0 <= event.instance_index < drawing.m:
            node = int(drawing.nodes[event.instance_index])
        if node is None:
            node = self.node_at_ray(np.asarray(event.ray_origin), np.asarray(event.ray_direction))
        if node is not None:
            self.click_node(node)

    def click_node(self, node: int) -> None:
        """What a click on a drawn node does: select it and show its hidden children."""
        with self._lock:
            drawing = self.tree_drawing
            row = drawing.row(node) if drawing is not None else None
            if row is not None and drawing is not None and drawing.n_hidden[row] > 0:
                self.expand_node(node)
            self.node_input.value = int(node)  # selects through the input's callback
            self.select_node(node)

    def node_at_ray(self, origin: np.ndarray, direction: np.ndarray) -> int | None:
        """Drawn node nearest to where a click ray meets the tree's plane (None: a miss)."""
        return tv.node_at_ray(self.tree_positions, origin, direction)

    def expand_node(self, node: int | None) -> None:
        """Draw all children of ``node`` (a no-op for None or a leaf)."""
        with self._lock:
            if node is None or self.tree is None:
                return
            self.tree_collapsed.discard(node)
            self.tree_expanded.add(node)
            self._redraw_tree()

    def collapse_node(self, node: int | None) -> None:
        """Hide the children of ``node``, but for the chosen path's."""
        with self._lock:
            if node is None or self.tree is None:
                return
            self.tree_expanded.discard(node)
            self.tree_collapsed.add(node)
            self._redraw_tree()

    def reset_tree_view(self) -> None:
        """Back to the collapse rule alone (the selection stays, revealed if hidden)."""
        with self._lock:
            if self.tree is None:
                return
            self.tree_expanded.clear()
            self.tree_collapsed.clear()
            node, self.selected_node = self.selected_node, None
            self._draw_tree(self.tree)
            if node is not None:
                self.select_node(node)

    def select_node(self, node: int) -> dict[str, Any] | None:
        """Show node ``node``'s values (L, U, L_tr, phi, ...); returns them.

        A node that is not drawn (collapsed away) is revealed: its ancestors are expanded.
        """
        with self._lock:
            tree, drawing = self.tree, self.tree_drawing
            if tree is None or drawing is None or not 0 <= node < drawing.n:
                return None
            if node == self.selected_node:
                return self.node_fields(node)
            if drawing.row(node) is None:
                self.tree_expanded.update(tv.ancestors(tree["parent"], node))
                self._draw_tree(tree)
                drawing = self.tree_drawing
                assert drawing is not None
            self.selected_node = node
            if int(self.node_input.value) != node:
                self.node_input.value = node
            fields = self.node_fields(node)
            row = drawing.row(node)
            n_children = int(drawing.n_children[row]) if row is not None else 0
            n_hidden = int(drawing.n_hidden[row]) if row is not None else 0
            self.node_markdown.content = panels.node_text(node, drawing.n, fields, n_children,
                                                          n_hidden)
            side = tv.tree_spacing(drawing.layout, self._tree_box)[2]
            if row is not None:
                self._set_lines("tree_selected", "/tree/selected",
                                self.tree_positions[node] + tv.square(side), tv.SELECTED_RGB,
                                3.0)
            return fields

    def node_fields(self, node: int) -> dict[str, Any]:
        """All recorded fields of a tree node, plus the bound gap."""
        return panels.node_fields(self.tree, node)

    # --- lifecycle ---

    def stop(self) -> None:
        """Stop playback and the server."""
        self._stopped.set()
        self._playing.clear()
        self._player.join(timeout=2.0)
        self.server.stop()


def serve(path: str | Path, host: str = "127.0.0.1", port: int = 8080,
          catalog: Catalog | None = None) -> ViewerApp:  # fmt: skip
    """Start the viewer on a file or run folder without blocking; returns the running app
    (``catalog``: the scan of ``path``, when the caller has one)."""
    return ViewerApp(path, host=host, port=port, catalog=catalog)


def serve_forever(app: ViewerApp) -> None:
    """Block until Ctrl-C, then stop ``app``."""
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()


def main(path: str | Path, host: str = "127.0.0.1", port: int = 8080) -> None:
    """Serve until interrupted (``hyplan view`` serves and announces the URL itself)."""
    app = serve(path, host=host, port=port)
    log.info("HyPlan viewer on %s (Ctrl-C to stop)", app.url)
    serve_forever(app)
