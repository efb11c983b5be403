"""The viser inspector: browse a classified map, hand-label patches, retrain, download.

``mapquality serve`` calls :func:`run_server`. Every browser tab is a viser client with its own GUI,
colour mode, selection and camera; the map, the hand labels (one :class:`LabelStore`, one lock) and
the model are shared, and every label edit recolours every client's map. Long work (loading,
retraining) runs in a worker thread with a progress bar and its button disabled.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
import viser

from app import picking, views
from app.state import MapSession, RetrainResult, retrain
from mapquality.errors import MapQualityError
from mapquality.export import export_html
from mapquality.io.maps import READ_EXTENSIONS
from mapquality.labels import LABEL_COLORS, LABEL_SHORT_NAMES
from mapquality.labelstore import LabelStore, labels_of, sidecar_path
from mapquality.per_scan import describe_scans, pct, scan_word
from mapquality.regions import format_extent

logger = logging.getLogger(__name__)

NotificationColor = Literal["blue", "red", "green", "yellow", "gray", "orange"]

UPLOAD_LIMIT_BYTES = 512 * 1024 * 1024
PICK_TOLERANCE_PX = 8.0
#: Seconds between looks at the label sidecar for labels another inspector saved.
SIDECAR_POLL_S = 2.0
#: the When dropdown's first entry (no window picked)
NO_WINDOW = "(pick a time window)"
NO_SCAN = "(pick a scan)"
#: the Where dropdown's first entry (no region picked)
NO_REGION = "(pick a place)"
MAP_SUFFIXES = READ_EXTENSIONS  # every format read_map reads


def default_work_dir() -> Path:
    """Where uploads and copies of read-only maps go: ``$MAPQUALITY_HOME`` or ``~/.local/share/mapquality``."""
    env = os.environ.get("MAPQUALITY_HOME")
    return Path(env) if env else Path.home() / ".local" / "share" / "mapquality"


def _static_text(name: str) -> str:
    return resources.files("app.static").joinpath(name).read_text(encoding="utf-8")


#: The sample map ``mapquality serve`` opens with no MAP: the one of the three on which the
#: bundled model shows all three kinds (158 local-error and 20 loop-closure patches of 742; on
#: ``town_small_seed1.ply`` it calls none a loop closure, README "The inspector").
SAMPLE_MAP = "town_small_seed2.ply"


def bundled_sample_map() -> Path | None:
    """The sample map ``mapquality serve`` opens with no MAP: :data:`SAMPLE_MAP` shipped in
    ``mapquality.sample_maps`` (else the first ``*.ply`` there), or None."""
    try:
        root = resources.files("mapquality.sample_maps")
        names = sorted(p.name for p in root.iterdir() if p.name.endswith(".ply"))
    except (ModuleNotFoundError, FileNotFoundError):
        return None
    if not names:
        return None
    return Path(str(root.joinpath(SAMPLE_MAP if SAMPLE_MAP in names else names[0])))


def _warm_untimed(prepared: Any) -> None:
    try:
        prepared.untimed_features()
    except Exception:  # a retrain computes (and reports) it again
        logger.debug("could not precompute the untimed features", exc_info=True)


@dataclass
class ClientUI:
    """One browser tab's GUI handles and view state."""

    client: viser.ClientHandle
    handles: dict[str, Any] = field(default_factory=dict)
    selection: list[int] = field(default_factory=list)
    visited: set[int] = field(default_factory=set)
    cloud: Any = None
    colors: np.ndarray | None = None  # (D, 3) uint8 what this tab's map currently shows
    sel_cloud: Any = None
    copy_cloud: Any = None
    mode: str = "predicted"
    show: str = "all"
    point_size: float = 0.0
    home_pos: np.ndarray | None = None  # where the camera was sent when the map was shown
    home_tol: float = 0.0  # how far from it a reported camera is another one (metres)
    home_checked: bool = False  # the client's first camera report was compared with it


class InspectorServer:
    """The inspector; see the module docstring.

    Args:
        map_path: map file to open, or None for the bundled sample map (synthesised if none ships).
        model_path: model JSON, or None for the bundled default model.
        host, port: where viser listens (127.0.0.1 unless told otherwise).
        work_dir: folder for uploads, copies of maps in read-only folders, and synthesised maps.
        upload_limit_bytes: larger uploads are refused.
        n_folds: spatial-block validation folds of a retrain.
        prior: a retrain also learns from the bundled synthetic maps
            (:data:`mapquality.pipeline.PRIOR_MAPS`; the Train tab's checkbox, on by default),
            made and prepared in the background once the first map is shown. False: neither
            (the box starts unticked, and they are made only if it is ticked).
    """

    def __init__(
        self,
        map_path: Path | None,
        model_path: Path | None,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        work_dir: Path | None = None,
        upload_limit_bytes: int = UPLOAD_LIMIT_BYTES,
        n_folds: int = 3,
        sigma_m: float | None = None,
        prior: bool = True,
        units: str = "auto",
        pmap: Any = None,
    ) -> None:
        if sigma_m is not None and not (math.isfinite(sigma_m) and sigma_m > 0):
            raise ValueError(f"sigma must be a finite number of metres > 0, found {sigma_m!r}")
        from mapquality.io import check_units

        try:
            check_units(units)
        except MapQualityError as exc:  # a bad argument, as a bad sigma is
            raise ValueError(str(exc)) from None
        self.sigma_m = sigma_m  # the sensor's range noise, when the user gave it (--sigma)
        self.units = units  # the coordinate unit of every map it reads (--units; read_map's)
        self.work_dir = Path(work_dir) if work_dir is not None else default_work_dir()
        self.upload_limit_bytes = int(upload_limit_bytes)
        self.map_line = ""  # "**name**: N points, P patches" of the map shown
        self.announce = False  # say on stderr when a map is ready (the command line's server)
        self.n_folds = int(n_folds)
        self.prior = bool(prior)
        self._prior: dict[str, list[tuple[Any, np.ndarray]]] = {}  # prepared prior maps by settings
        self._prior_lock = threading.Lock()  # one preparation however many ask at once
        self.session: MapSession | None = None
        self.model: Any = None
        self.model_path: Path | None = None
        self.model_history: list[tuple[Any, Path | None]] = []
        self.notices: list[str] = []  # about the server (model, read-only folder); shown on every page
        self.map_notices: list[str] = []  # about the current map and its prediction
        self.last_retrain: RetrainResult | None = None
        self.ready = threading.Event()
        self.status_text = "Starting…"
        self.progress = 0.0
        self.busy: str = ""
        self.timings: dict[str, float] = {}
        self._t_start = time.perf_counter()
        self._lock = threading.RLock()  # guards session/model swaps and the UI registry
        self._edit_lock = threading.Lock()  # every label edit goes through this one lock
        self._stopped = threading.Event()
        self._uis: dict[int, ClientUI] = {}
        self._load_model(model_path)

        self.server = viser.ViserServer(host=host, port=port, label="mapquality inspector")
        self.server.scene.set_up_direction("+z")
        self.server.gui.main_panel.dock_right()
        self.server.gui.configure_theme(control_width="large", dark_mode=False,
                                        show_logo=False, brand_color=(40, 90, 230))
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._register_pointer()
        first = self._resolve_map(map_path)
        if model_path is None:  # no --model: the model last retrained on this map, if any
            self._adopt_retrained(first)
        self._worker(self._load, first, pmap, name="load")
        threading.Thread(target=self._watch_sidecar, daemon=True, name="mapquality-sidecar").start()

    # ================================================================ lifecycle
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def stop(self) -> None:
        """Stop the viser server (labels are already on disk)."""
        self._stopped.set()
        self.server.stop()

    def _watch_sidecar(self) -> None:
        """Every :data:`SIDECAR_POLL_S`, take over the labels another inspector (another process
        on this map: ``serve`` takes the next free port) saved to the sidecar, and show them in
        every tab: before, they appeared only at this inspector's next edit or download."""
        while not self._stopped.wait(SIDECAR_POLL_S):
            s = self.session
            if s is None or not s.store.changed_on_disk():
                continue
            try:
                with self._edit_lock:
                    if s is not self.session or not s.store.refresh():
                        continue
                    self._recolour_all()
                self._set_status(self._with_map("labels another inspector saved on this map are shown"),
                                 self.progress)
            except Exception:  # a sidecar being replaced, a tab closing: the next poll tries again
                logger.debug("taking over the sidecar failed", exc_info=True)

    def wait_ready(self, timeout: float = 60.0) -> bool:
        """Block until the first map is loaded and coloured (or ``timeout`` seconds pass)."""
        return self.ready.wait(timeout)

    def _worker(self, fn: Callable[..., object], *args: Any, name: str) -> threading.Thread:
        def run() -> None:
            try:
                fn(*args)
            except Exception as exc:  # a worker must never take the server down; the user is told
                logger.exception("%s failed", name)
                said = " ".join(str(exc).split())[:200]
                self._set_status(f"{name} failed ({type(exc).__name__}{': ' + said if said else ''}); the "
                                 "server's log has the details", 0.0)

        t = threading.Thread(target=run, name=f"mapquality-{name}", daemon=True)
        t.start()
        return t

    # ================================================================ model & map loading
    def _load_model(self, model_path: Path | None) -> None:
        from mapquality.pipeline import MapQualityModel
        from mapquality.pipeline import model_path as resolve

        path = resolve(model_path)  # a file, or a bundled model's name (default, aerial)
        try:
            self.model = MapQualityModel.load(path)
            self.model_path = path
        except MapQualityError as exc:
            if model_path is not None:
                raise
            self.model = None
            logger.warning("no usable default model: %s", exc)
            self.notices.append(
                f"No model: {exc}. The map is shown unclassified; label patches of every class and retrain.")
        self.model_history = [(self.model, self.model_path)] if self.model is not None else []

    def _adopt_retrained(self, map_path: Path) -> None:
        """Start from the newest model retrained on this map in an earlier session (its
        ``<map>.models/model_vN.json``), the bundled one before it in the history (Revert goes
        back to it), with a notice; a file that cannot be read is left, with a log line."""
        from mapquality.pipeline import MapQualityModel

        folder = map_path.with_name(map_path.name + ".models")
        found = sorted(folder.glob("model_v*.json"), key=_version_of)
        chosen = _model_in_use(folder)
        if chosen == "":  # reverted to the model the inspector starts with: keep to it
            if found:
                self.notices.append("Using the model this map was reverted to last time; a retrained one "
                                    f"(newest: {found[-1].name}) is beside it in {folder.name}.")
            return
        if chosen is not None:
            found = [p for p in found if p.name != chosen] + [p for p in found if p.name == chosen]
        for path in reversed(found):
            try:
                model = MapQualityModel.load(path)
            except MapQualityError as exc:
                logger.warning("retrained model %s not used: %s", path, exc)
                continue
            self.model, self.model_path = model, path
            self.model_history.append((model, path))
            self.notices.append(f"Using model v{model.version}, retrained on this map before ({path.name}); "
                                "Revert goes back to the bundled model.")
            return

    def _config(self) -> Any:
        """The current model's settings (defaults without a model), with a given --sigma."""
        from mapquality.config import PipelineConfig

        cfg = self.model.config if self.model is not None else PipelineConfig()
        return cfg.with_sigma(self.sigma_m)

    def _resolve_map(self, map_path: Path | None) -> Path:
        """A writable map path: the given one, a copy in work_dir if its folder is read-only, or a sample."""
        if map_path is None:
            sample = bundled_sample_map()
            self.work_dir.mkdir(parents=True, exist_ok=True)
            if sample is not None:
                dest = self.work_dir / sample.name
                if not dest.exists():
                    shutil.copyfile(sample, dest)
                return dest
            from mapquality.io import write_ply
            from mapquality.synth import synthesize

            dest = self.work_dir / "synth_small_seed1.ply"
            if not dest.exists():
                write_ply(dest, synthesize(preset="small", seed=1))
            return dest
        p = Path(map_path).resolve()
        if not os.access(p.parent, os.W_OK):
            dest = _kept_copy(p, self.work_dir / "copies")
            self.notices.append(f"{p.parent} is read-only: labels are kept next to a copy at {dest}")
            return dest
        return p

    def _load(self, path: Path, pmap: Any = None) -> None:
        """Read, prepare and classify ``path``; swap it in only if every step succeeds."""
        from mapquality.io import read_map
        from mapquality.pipeline import prepare

        self.busy = "load"
        self._set_buttons_disabled(True)
        t0 = time.perf_counter()
        try:
            self._set_status(f"Loading {path.name}…", 2)
            if pmap is None:
                pmap = read_map(path, units=self.units)
            stage_base = {"segment": 10, "graph": 45, "features": 60, "stage1": 80, "stage2": 90}
            names = {"segment": "Segmenting into plane patches", "graph": "Building the patch graph",
                     "features": "Computing features", "stage1": "Stage 1: plausible vs suspicious",
                     "stage2": "Stage 2: loop closure vs local error"}

            def prog(stage: str, frac: float) -> None:
                base = stage_base.get(stage, 50)
                span = {"segment": 35, "graph": 15, "features": 20, "stage1": 10, "stage2": 8}.get(stage, 5)
                self._set_status(f"{names.get(stage, stage)}…", base + span * float(frac))

            _check_memory(pmap.n_points, path.name)
            prepared = prepare(pmap, self._config(), progress=prog)
            prediction = None
            model_notice = ""
            if self.model is not None:
                try:
                    prediction = self.model.predict(prepared, progress=prog)
                except MapQualityError as exc:  # e.g. a model made for other features: show the map anyway
                    logger.warning("model v%s cannot classify %s: %s", self.model.version, path.name, exc)
                    model_notice = (f"Model v{self.model.version} cannot classify this map ({exc}). "
                                    "The map is shown unclassified; label patches of every class and retrain.")
            store = LabelStore.for_map(path, pmap.file_local_xyz(), pmap.origin_xyz)
            session = MapSession(path, prepared, prediction, store)
        except Exception as exc:  # any failure: tell the user, keep the current map and labels
            logger.warning("could not load %s", path, exc_info=not isinstance(exc, MapQualityError))
            msg = str(exc) if isinstance(exc, MapQualityError) else f"{type(exc).__name__}: {exc}"
            kept = " The current map is unchanged." if self.session is not None else ""
            self._set_status(f"Could not load {path.name}: {msg}.{kept}", 0)
            self._notify_all("Could not load map", f"{path.name}: {msg}.{kept}", color="red")
            return
        finally:
            self.busy = ""
            self._set_buttons_disabled(False)
        with self._lock:
            self.session = session
            self.map_notices = [*store.notices, *(prediction.notices if prediction is not None else prepared.notices),
                                *([model_notice] if model_notice else [])]
            uis = list(self._uis.values())
        for ui in uis:
            ui.selection.clear()
            ui.visited.clear()
            self._build_scene(ui, move_camera=True)
            self._update_panel(ui)  # the selection of the map before is gone: say so in every tab
        for ui in uis:
            self._update_notices(ui)
        self.timings["load_s"] = time.perf_counter() - t0
        self.timings["first_coloured_s"] = time.perf_counter() - self._t_start
        self.map_line = f"**{path.name}**: {pmap.n_points:,} points, {session.n_patches:,} patches"
        self._set_status(f"{self.map_line} (ready in {self.timings['load_s']:.1f} s)", 100)
        if self.announce:  # the command line: the terminal hears when the map is ready too
            print(f"mapquality: {path.name} ready: {pmap.n_points:,} points, {session.n_patches:,} patches "
                  f"({self.timings['load_s']:.1f} s)", file=sys.stderr, flush=True)
        for n in self.map_notices:
            self._notify_all("Note", n, color="yellow")
        self.ready.set()
        # a retrain needs this map's features as a map without time would show them (for the
        # model's spatial-only stage 1); compute them now, while the user looks at the map
        threading.Thread(target=self._warm, args=(prepared,), daemon=True, name="warm").start()

    def _warm(self, prepared: Any) -> None:
        """Background work a retrain will need, done while the user looks at the map, at the
        lowest CPU priority (Linux: per thread) so that clicks and labels keep theirs."""
        with contextlib.suppress(AttributeError, OSError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        _warm_untimed(prepared)
        if self.prior:
            try:
                self.prior_training()
            except Exception:  # a retrain makes them again (and reports what fails)
                logger.debug("could not prepare the synthetic prior maps", exc_info=True)

    def prior_names(self) -> list[str]:
        """The synthetic maps a retrain of the current model learns beside (``synth:preset:seed``):
        street-level ones, or airborne surveys for the airborne model."""
        from mapquality.pipeline import prior_maps_for

        return [f"synth:{p}:{k}" for p, k in prior_maps_for(self.model)]

    def prior_training(self) -> list[tuple[Any, np.ndarray]]:
        """The bundled synthetic maps for the current model (:meth:`prior_names`) prepared with
        its settings, with their truth labels (made once per settings, ~10-25 s; later calls
        return them at once)."""
        from mapquality.pipeline import prior_config, prior_maps, prior_maps_for

        cfg = self._config()
        maps = prior_maps_for(self.model)
        key = json.dumps([maps, prior_config(cfg).to_dict()], sort_keys=True, default=str)
        with self._prior_lock:
            if key not in self._prior:
                made = prior_maps(cfg, maps)
                self._prior[key] = [(pm, np.asarray(pm.pmap.labels, dtype=np.uint8)) for pm in made]
            return self._prior[key]

    # ================================================================ status & broadcast
    def _set_status(self, text: str, percent: float) -> None:
        self.status_text, self.progress = text, float(np.clip(percent, 0, 100))
        for ui in list(self._uis.values()):
            try:
                ui.handles["status"].content = self.status_text
                ui.handles["progress"].value = self.progress
                ui.handles["progress"].visible = 0 < self.progress < 100 or bool(self.busy)
            except Exception:  # a tab that is closing must not stop the others from updating
                logger.debug("status update failed for client %s", ui.client.client_id, exc_info=True)

    def _with_map(self, event: str) -> str:
        """A finished step's status with the map it is about before it (a tab opened later reads
        the map's line first, not only the last thing that happened)."""
        return f"{self.map_line} · {event}" if self.map_line else event[:1].upper() + event[1:]

    def _notices_markdown(self) -> str:
        notes = [*self.notices, *self.map_notices]
        text = "\n\n".join(f"⚠ {n}" for n in notes)
        if any(opt in n for n in notes for opt in ("--units", "--model", "--sigma")):
            # the notes are the command line's; in the browser those options are the server's
            text += ("\n\n_Options such as `--units`, `--model` and `--sigma` are given when the inspector is "
                     "started: `mapquality serve MAP --units ft --model aerial`._")
        return text

    def _update_notices(self, ui: ClientUI) -> None:
        try:
            ui.handles["notices"].content = self._notices_markdown()
            ui.handles["notices"].visible = bool(self.notices or self.map_notices)
        except Exception:
            logger.debug("notice update failed for client %s", ui.client.client_id, exc_info=True)

    def _notify_all(self, title: str, body: str, *, color: NotificationColor = "blue") -> None:
        for ui in list(self._uis.values()):
            self._notify(ui, title, body, color=color)

    @staticmethod
    def _notify(ui: ClientUI, title: str, body: str, *, color: NotificationColor = "blue") -> None:
        try:
            ui.client.add_notification(title, body, color=color, auto_close_seconds=8.0)
        except Exception:
            logger.debug("notification failed", exc_info=True)

    def _set_buttons_disabled(self, disabled: bool) -> None:
        for ui in list(self._uis.values()):
            for key in ("retrain", "upload"):
                if key in ui.handles:
                    ui.handles[key].disabled = disabled

    # ================================================================ clients
    def _on_connect(self, client: viser.ClientHandle) -> None:
        ui = ClientUI(client)
        self._build_gui(ui)
        with self._lock:
            self._uis[client.client_id] = ui
        client.camera.on_update(lambda _cam: self._first_camera_report(ui))
        if self.session is not None:
            self._build_scene(ui, move_camera=True)

    def _first_camera_report(self, ui: ClientUI) -> None:
        """Send the home view again if the tab's first camera report is not it: a tab that
        reported its own starting camera after the server set one (a reload on a busy machine)
        opened looking past the map."""
        if ui.home_checked or ui.home_pos is None or self.session is None:
            return
        ui.home_checked = True
        try:
            pos = np.asarray(ui.client.camera.position, dtype=np.float64)
        except (AssertionError, AttributeError, TypeError, ValueError):
            return
        if np.linalg.norm(pos - ui.home_pos) > ui.home_tol:
            logger.debug("tab %s reported another camera than the home view; sent again", ui.client.client_id)
            self._move_camera_home(ui)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._uis.pop(client.client_id, None)

    def _build_gui(self, ui: ClientUI) -> None:
        gui = ui.client.gui
        h = ui.handles
        h["status"] = gui.add_markdown(self.status_text)
        h["progress"] = gui.add_progress_bar(self.progress, animated=True, visible=self.progress < 100)
        h["notices"] = gui.add_markdown(self._notices_markdown(), visible=bool(self.notices or self.map_notices))
        h["legend"] = gui.add_markdown("")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Label", viser.Icon.TAG):
            h["selinfo"] = gui.add_markdown("_Nothing selected._")
            colors = {1: (40, 90, 230), 2: (220, 40, 40), 3: (30, 170, 60), 0: (150, 150, 150)}
            for code, label in ((1, "Plausible"), (2, "Local error"), (3, "Loop closure"), (0, "Unlabel")):
                b = gui.add_button(label, color=colors[code], hint=f"label the selection '{LABEL_SHORT_NAMES[code]}'")
                b.on_click(self._label_callback(code))
                h[f"label{code}"] = b
            h["undo"] = gui.add_button("Undo", icon=viser.Icon.ARROW_BACK_UP)
            h["undo"].on_click(self._by_user(lambda c: self._on_undo(c, redo=False)))
            h["redo"] = gui.add_button("Redo", icon=viser.Icon.ARROW_FORWARD_UP)
            h["redo"].on_click(self._by_user(lambda c: self._on_undo(c, redo=True)))
            h["next"] = gui.add_button("Next most uncertain", icon=viser.Icon.PLAYER_TRACK_NEXT)
            h["next"].on_click(self._by_user(lambda c: self._on_next(c)))
            h["next_susp"] = gui.add_button(
                "Next suspicious", icon=viser.Icon.ALERT_TRIANGLE,
                hint="fly to the unvisited, unlabelled flagged patch with the most suspicious points "
                     "(its points times its p(suspicious))")
            h["next_susp"].on_click(self._by_user(lambda c: self._on_next(c, suspicious=True)))
            h["where"] = gui.add_dropdown(
                "Where", (NO_REGION,), initial_value=NO_REGION, visible=False,
                hint="the places with flagged data (flagged points whose 1 m cells touch), most suspicious "
                     "points first; pick one to select its flagged patches and fly there")
            h["where"].on_update(self._by_user(lambda c: self._on_region(c)))
            h["when"] = gui.add_dropdown(
                "When", (NO_WINDOW,), initial_value=NO_WINDOW, visible=False,
                hint="the stretches of the recording whose data is flagged (a local error: a failed "
                     "scan match then; a loop closure: a revisit); pick one to select the flagged "
                     "patches built in it and fly there")
            h["when"].on_update(self._by_user(lambda c: self._on_window(c)))
            h["scan"] = gui.add_dropdown(
                "Scan", (NO_SCAN,), initial_value=NO_SCAN, visible=False,
                hint="the scans (flight lines) of the map with flagged data, likeliest wrong first: the "
                     "share of a scan's flags that is the odd one out marks the wrong side; pick one to "
                     "select the flagged patches mostly from it and fly there")
            h["scan"].on_update(self._by_user(lambda c: self._on_scan(c)))
            h["clear"] = gui.add_button("Clear selection", icon=viser.Icon.X)
            h["clear"].on_click(self._by_user(lambda c: self._select(c, [], "replace")))
            h["panel"] = gui.add_markdown(views.patch_panel_markdown({}))
        with tabs.add_tab("View", viser.Icon.EYE):
            h["mode"] = gui.add_dropdown("Colour by", views.COLOR_MODES, initial_value="predicted")
            h["mode"].on_update(self._by_user(lambda c: self._on_view(c)))
            h["show"] = gui.add_dropdown(
                "Show", ("all", "plausible", "local error", "loop closure", "hand-labelled", "unlabelled"),
                initial_value="all", hint="other points are drawn dark")
            h["show"].on_update(self._by_user(lambda c: self._on_view(c)))
            h["size"] = gui.add_slider("Point size", min=0.2, max=4.0, step=0.1, initial_value=1.0)
            h["size"].on_update(self._by_user(lambda c: self._on_size(c)))
            h["show_copy"] = gui.add_checkbox(
                "Show the copy", True,
                hint="draw the second layer of the selected patches in magenta: the points in front "
                     "of or behind them that their copy evidence counts")
            h["show_copy"].on_update(self._by_user(lambda c: self._on_show_copy(c)))
            h["reset"] = gui.add_button("Reset camera", icon=viser.Icon.HOME)
            h["reset"].on_click(self._by_user(lambda c: self._move_camera_home(self._ui(c))))
        with tabs.add_tab("Train", viser.Icon.BRAIN):
            h["extra"] = gui.add_text("Extra labelled maps", "", hint="comma-separated paths of maps with a label field or sidecar")
            h["prior"] = gui.add_checkbox(
                "Also learn from the synthetic maps (while you have fewer labels)", initial_value=self.prior,
                hint="three of the bundled model's small synthetic training maps, beside your labels: "
                     "a retrain on a few labels of one map alone is unstable; beside these it keeps "
                     "what they teach and your labels adjust it")
            h["retrain"] = gui.add_button("Retrain from hand labels", icon=viser.Icon.REFRESH, color="blue")
            h["retrain"].on_click(self._by_user(lambda c: self._on_retrain(c)))
            h["revert"] = gui.add_button("Revert to previous model", icon=viser.Icon.ARROW_BACK_UP,
                                         disabled=len(self.model_history) < 2)
            h["revert"].on_click(self._by_user(lambda c: self._on_revert(c)))
            h["metrics"] = gui.add_markdown(self._model_markdown())
            h["plot_holder"] = gui.add_folder("Validation confusion matrix", visible=False)
        with tabs.add_tab("Files", viser.Icon.FILE):
            h["upload"] = gui.add_upload_button("Open a map (upload)", icon=viser.Icon.UPLOAD,
                                                hint=f"PLY, PCD, LAS/LAZ, NPZ, E57 up to {self.upload_limit_bytes // 2**20} MB")
            h["upload"].on_upload(lambda e: self._on_upload(e.client, e.target.value))
            for key, label, hint in (
                    ("dl_map", "Download labelled map", ("PLY with label, pred, patch, confidence; a PCD map as PCD, a "
                                                         "LAS map as LAZ with its header and dimensions")),
                    ("dl_model", "Download model (JSON)", None), ("dl_labels", "Download labels (NPZ)", None),
                    ("dl_html", "Export scene (HTML)", "one standalone page with classify's summary")):
                h[key] = gui.add_button(label, icon=viser.Icon.DOWNLOAD, hint=hint)
                h[key].on_click(lambda e, k=key: self._on_download(e.client, k))
        with tabs.add_tab("Help", viser.Icon.HELP):
            gui.add_markdown(_static_text("help.md"))

    @staticmethod
    def _by_user(fn: Callable[[viser.ClientHandle], object]) -> Callable[[Any], None]:
        """A GUI callback that runs ``fn(client)`` for what a user did in a tab, and nothing for
        an update the server made itself: setting a dropdown's options (a new prediction's Where,
        When and Scan lists) fires its update callback with no client, which once failed a
        retrain or revert half way (the map recoloured, the panel naming the model before)."""

        def callback(event: Any) -> None:
            if event.client is not None:
                fn(event.client)

        return callback

    def _ui(self, client: viser.ClientHandle) -> ClientUI:
        with self._lock:
            ui = self._uis.get(client.client_id)
        if ui is None:  # a callback raced the connect handler: register on the fly
            ui = ClientUI(client)
            self._build_gui(ui)
            with self._lock:
                self._uis[client.client_id] = ui
        return ui

    # ================================================================ scene
    def _colors_for(self, ui: ClientUI, s: MapSession, positions: np.ndarray | None = None) -> np.ndarray:
        """(D, 3) uint8 colours of this tab's displayed points (or of ``positions`` only)."""
        arr = s.display_arrays(positions)
        col = views.point_colors(ui.mode, **arr)
        if ui.show != "all":
            keep = {
                "plausible": arr["pred"] == 1, "local error": arr["pred"] == 2, "loop closure": arr["pred"] == 3,
                "hand-labelled": arr["hand"] > 0, "unlabelled": arr["hand"] == 0,
            }[ui.show]
            col = col.copy()
            col[~keep] = (45, 45, 48)
        return col

    def _point_size(self, s: MapSession, ui: ClientUI) -> float:
        """1.2 x the map's typical point spacing times the slider value (metres), so surfaces look
        closed at any density."""
        return max(1.2 * s.point_spacing_m, 1e-3) * float(ui.handles["size"].value if "size" in ui.handles else 1.0)

    def _build_scene(self, ui: ClientUI, *, move_camera: bool) -> None:
        s = self.session
        if s is None:
            return
        ui.colors = self._colors_for(ui, s)
        with ui.client.atomic():
            ui.cloud = ui.client.scene.add_point_cloud(
                "/map", s.display_xyz, ui.colors.copy(), point_size=self._point_size(s, ui),
                precision="float32", point_shape="rounded", point_shading="flat")
            self._update_selection_cloud(ui)
        self._update_legend(ui)
        ui.handles["metrics"].content = self._model_markdown()
        ui.handles["revert"].disabled = len(self.model_history) < 2
        if move_camera:
            self._move_camera_home(ui)

    def _move_camera_home(self, ui: ClientUI) -> None:
        s = self.session
        if s is None:
            return
        pos, centre, ext = home_view(s.display_xyz, self._fov(ui))
        ui.home_pos, ui.home_tol = np.asarray(pos, dtype=np.float64), 1e-3 * max(float(ext), 1e-6)
        with ui.client.atomic():
            ui.client.camera.far = 20 * ext
            # viser moves the target along with the position (keeping the view direction), so
            # the target is set again after it; the first one only primes a camera the client
            # has not reported yet (its position cannot be read before)
            ui.client.camera.look_at = centre
            ui.client.camera.position = pos
            ui.client.camera.look_at = centre
        self.server.initial_camera.position = tuple(pos)
        self.server.initial_camera.look_at = tuple(centre)

    @staticmethod
    def _fov(ui: ClientUI) -> float:
        try:
            f = float(ui.client.camera.fov)
            aspect = float(ui.client.camera.aspect)
        except (AssertionError, AttributeError, TypeError, ValueError):  # camera not reported yet
            return np.deg2rad(50.0)
        # the narrower of the vertical and horizontal fields of view
        return min(f, 2 * np.arctan(np.tan(f / 2) * aspect)) if f > 0 and aspect > 0 else np.deg2rad(50.0)

    def _update_selection_cloud(self, ui: ClientUI) -> None:
        """The selected patches drawn in the selection colour, and (``Show the copy``) their
        second layer in the copy colour -- a copy merged into a selected patch too, so the
        patch's own layer stays yellow and its copy magenta."""
        s = self.session
        if s is None:
            return
        mask = s.display_mask_of(np.array(ui.selection, dtype=np.int64))
        copy = np.zeros(mask.shape[0], dtype=bool)
        if ui.selection and self._shows_copy(ui):
            copy[s.display_positions_of(s.copy_points_of(ui.selection))] = True
        for name, shown, color in (("/selection", mask & ~copy, views.SELECTION_COLOR),
                                   ("/copy", copy, views.COPY_COLOR)):
            pts = s.display_xyz[shown]
            handle = ui.client.scene.add_point_cloud(
                name, pts if pts.shape[0] else np.zeros((1, 3), np.float32), np.array(color, dtype=np.uint8),
                point_size=1.6 * self._point_size(s, ui), precision="float32", point_shape="rounded",
                point_shading="flat", visible=bool(shown.any()))
            if name == "/selection":
                ui.sel_cloud = handle
            else:
                ui.copy_cloud = handle

    @staticmethod
    def _shows_copy(ui: ClientUI) -> bool:
        """Whether this tab draws the selection's copy (View > Show the copy; on by default)."""
        h = ui.handles.get("show_copy")
        return True if h is None else bool(h.value)

    def _update_legend(self, ui: ClientUI) -> None:
        s = self.session
        if s is None:
            return
        ui.handles["legend"].content = views.legend_markdown(
            None if s.prediction is None else s.prediction.patch_pred, s.patch_hand_labels(), ui.mode,
            n_points=s.prepared.pmap.n_points, n_patches=s.n_patches, time_span_s=s.time_span_s,
            n_shown=int(s.display_idx.size), has_time=s.prepared.pmap.times_s is not None)
        self._update_windows(ui)

    def _recolour_all(self) -> None:
        """Send new colours (only colours) to every client, and refresh legends and panels."""
        s = self.session
        if s is None:
            return
        for ui in list(self._uis.values()):
            if ui.cloud is None:
                continue
            ui.colors = self._colors_for(ui, s)
            ui.cloud.colors = ui.colors.copy()  # viser compares with what it holds: never share
            self._update_legend(ui)
            self._update_panel(ui)

    def _after_edit(self, point_idx: np.ndarray) -> None:
        """One label edit of the points ``point_idx`` landed: recolour only what it changed.

        Colour modes that do not show hand labels get no new colours at all; the others get their
        cached colour array with the edited points recomputed.
        """
        s = self.session
        if s is None:
            return
        s.note_edit(point_idx)
        pos = s.display_positions_of(point_idx)
        for ui in list(self._uis.values()):
            if ui.cloud is None:
                continue
            shows_hand = ui.mode in ("predicted", "hand label") or ui.show in ("hand-labelled", "unlabelled")
            if ui.colors is not None and shows_hand and pos.size:
                ui.colors[pos] = self._colors_for(ui, s, pos)
                ui.cloud.colors = ui.colors.copy()  # viser compares with what it holds: never share
            self._update_legend(ui)
            self._update_panel(ui)

    # ================================================================ selection
    def _register_pointer(self) -> None:
        scene = self.server.scene
        scene.on_click()(lambda e: self._on_click(e, "replace"))
        scene.on_click(modifier="shift")(lambda e: self._on_click(e, "add"))
        scene.on_click(modifier="cmd/ctrl")(lambda e: self._on_click(e, "remove"))
        scene.on_rect_select(modifier="shift")(lambda e: self._on_rect(e, "add"))
        scene.on_rect_select(modifier="cmd/ctrl+shift")(lambda e: self._on_rect(e, "remove"))

    @staticmethod
    def camera_state(client: viser.ClientHandle) -> picking.CameraState:
        cam = client.camera
        return picking.CameraState(np.asarray(cam.position, float), np.asarray(cam.wxyz, float),
                                   float(cam.fov), float(cam.aspect), int(cam.image_height) or 720)

    def pick(self, client: viser.ClientHandle, ray_origin: Any, ray_direction: Any) -> int:
        """The patch under a click's ray for this client's camera; -1 if none."""
        s = self.session
        if s is None:
            return -1
        try:
            tol = picking.angular_tolerance(PICK_TOLERANCE_PX, self.camera_state(client))
        except (AssertionError, ValueError):
            tol = 0.01
        return picking.pick_patch(s.display_xyz, s.display_patch, np.asarray(ray_origin), np.asarray(ray_direction), tol)

    def _on_click(self, event: Any, how: str) -> None:
        p = self.pick(event.client, event.ray_origin, event.ray_direction)
        if p < 0:
            if how == "replace":
                self._select(event.client, [], "replace")
            return
        self._select(event.client, [p], how)

    def _on_rect(self, event: Any, how: str) -> None:
        s = self.session
        if s is None:
            return
        cam = self.camera_state(event.client)
        inside = picking.points_in_rect(s.display_xyz, cam, event.screen_min, event.screen_max)
        self._select(event.client, picking.patches_in_rect(inside, s.display_patch, s.n_patches).tolist(), how)

    def _select(self, client: viser.ClientHandle, patches: list[int], how: str) -> None:
        ui = self._ui(client)
        if how == "replace":
            ui.selection = list(dict.fromkeys(patches))
        elif how == "add":
            ui.selection = list(dict.fromkeys([*ui.selection, *patches]))
        else:
            drop = set(patches)
            ui.selection = [p for p in ui.selection if p not in drop]
        with client.atomic():
            self._update_selection_cloud(ui)
        self._update_panel(ui)

    def _update_panel(self, ui: ClientUI) -> None:
        s = self.session
        n = len(ui.selection)
        if s is None or n == 0:
            ui.handles["selinfo"].content = views.selection_markdown(0, None, np.zeros(0, np.uint8))
            ui.handles["panel"].content = views.patch_panel_markdown({})
            return
        sel = np.asarray(ui.selection, dtype=np.int64)
        ui.handles["selinfo"].content = views.selection_markdown(
            int(s.prepared.patches.n_points[sel].sum()),
            None if s.prediction is None else np.asarray(s.prediction.patch_pred)[sel],
            s.patch_hand_labels()[sel])
        info = s.patch_info(ui.selection[-1])
        info["n_selected"] = n
        if self._shows_copy(ui):
            info["copy_shown"] = int(s.copy_points_of([ui.selection[-1]]).size)
        ui.handles["panel"].content = views.patch_panel_markdown(info)

    # ================================================================ labelling
    def relabel(self, patches: list[int], label: int, *, client: str = "server") -> float:
        """Give every point of ``patches`` the hand label ``label``, save, recolour all clients.

        Returns:
            Server-side seconds for the edit and the colour updates.
        """
        t0 = time.perf_counter()
        s = self.session
        if s is None or not patches:
            return 0.0
        with self._edit_lock:
            edit = s.store.set_labels(s.point_indices_of(np.asarray(patches, dtype=np.int64)), label, client=client)
            if edit is not None:
                self._after_edit(edit.indices)
        return time.perf_counter() - t0

    def _label_callback(self, label: int) -> Callable[[viser.GuiEvent], None]:
        """The click handler of one label button."""

        def on_click(event: viser.GuiEvent) -> None:
            if event.client is not None:
                self._on_label(event.client, label)

        return on_click

    def _on_label(self, client: viser.ClientHandle, label: int) -> None:
        ui = self._ui(client)
        if not ui.selection:
            self._notify(ui, "Nothing selected", "Click a patch first (shift+drag selects a box).", color="yellow")
            return
        try:
            dt = self.relabel(list(ui.selection), label, client=f"client {client.client_id}")
        except (MapQualityError, OSError) as exc:
            self._notify(ui, "Label not saved", str(exc), color="red")
            return
        self.timings["last_relabel_s"] = dt

    def _on_undo(self, client: viser.ClientHandle, *, redo: bool) -> None:
        s = self.session
        if s is None:
            return
        with self._edit_lock:
            who = f"client {client.client_id}"
            try:
                edit = s.store.redo(client=who) if redo else s.store.undo(client=who)
            except (OSError, MapQualityError) as exc:  # a folder gone or read-only: nothing changed
                self._notify(self._ui(client), "Not saved", str(exc), color="red")
                return
            if edit is None:
                self._notify(self._ui(client), "Nothing to " + ("redo" if redo else "undo"),
                             "Undo and redo take back this tab's own labels.", color="yellow")
                return
            if edit.indices.size == 0:
                self._notify(self._ui(client), ("Redone" if redo else "Undone") + ": nothing changed",
                             "another tab has labelled those points since", color="yellow")
            self._after_edit(edit.indices)

    def _on_next(self, client: viser.ClientHandle, suspicious: bool = False) -> None:
        ui = self._ui(client)
        s = self.session
        if s is None:
            return
        p = s.most_suspicious(ui.visited) if suspicious else s.most_uncertain(ui.visited)
        if p < 0:
            what = "flagged patch" if suspicious else "patch"
            self._notify(ui, "Review queue empty", f"Every {what} is hand-labelled or visited.", color="green")
            return
        ui.visited.add(p)
        self._select(client, [p], "replace")
        ps = s.prepared.patches
        centre = ps.centroids[p]
        size = float(np.max(ps.bbox_max[p] - ps.bbox_min[p])) or 1.0
        self._fly_to(client, centre, max(3.0 * size, 2.0))

    @staticmethod
    def _fly_to(client: viser.ClientHandle, centre: np.ndarray, dist: float) -> None:
        """Look at ``centre`` from ``dist`` metres away, obliquely from above (what the review
        buttons and the When list do)."""
        with client.atomic():
            client.camera.position = centre + np.array([-0.5, -0.7, 0.5]) * dist
            client.camera.look_at = centre

    def _window_options(self) -> tuple[str, ...]:
        s = self.session
        if s is None:
            return (NO_WINDOW,)
        # short (the dropdown is narrow): "1. local error 27.6-33.1 s (61% of 8,120)", seconds
        # from the start of the recording; a loop closure adds its other end ("↔ 212.0 s")
        return (NO_WINDOW, *(f"{k + 1}. {w['name']} {w['from_start_s'][0]:.1f}-{w['from_start_s'][1]:.1f} s "
                             f"({w['share']:.0%} of {w['n_points']:,})"
                             + ("" if w.get("revisited_from_start_s") is None else f" ↔ {w['revisited_from_start_s']:.1f} s")
                             for k, w in enumerate(s.time_windows())))

    def _region_options(self) -> tuple[str, ...]:
        s = self.session
        if s is None:
            return (NO_REGION,)
        # short: "1. local error, 6,035 points, 68 x 7 m"
        return (NO_REGION, *(f"{r['region']}. {LABEL_SHORT_NAMES[r['label']]}, {r['n_points']:,} points, "
                             f"{format_extent(r['extent_m'][:2])}" for r in s.regions()))

    def _scan_options(self) -> tuple[str, ...]:
        s = self.session
        summary = None if s is None else s.scan_summary()
        if summary is None:
            return (NO_SCAN,)
        what = scan_word(summary["field"])
        # short: "1. scan 1 (0.1 s): 33% flagged, 63% odd", the seconds from the start of the recording

        def when(r: dict[str, Any]) -> str:
            return "" if r.get("from_start_s") is None else f" ({r['from_start_s'][0]:.1f} s)"

        return (NO_SCAN, *(f"{k + 1}. {what} {r['scan']}{when(r)}: {pct(r['flagged_share'])} flagged"
                           + ("" if r.get("odd_share") is None else f", {pct(r['odd_share'])} odd")
                           for k, r in enumerate(summary["scans"])))

    def _update_windows(self, ui: ClientUI) -> None:
        """The Where, When and Scan dropdowns list the current prediction's regions, windows and
        scans (left as they are if unchanged); each is hidden when it has nothing to list."""
        for key, opts in (("where", self._region_options()), ("when", self._window_options()),
                          ("scan", self._scan_options())):
            h = ui.handles.get(key)
            if h is None:
                continue
            if tuple(h.options) != opts:
                h.options = opts  # viser falls back to the first option when the value is gone
            visible = len(opts) > 1  # no time / no scan field, or nothing flagged
            if h.visible != visible:
                h.visible = visible

    def _picked(self, ui: ClientUI, key: str, none: str, n: int) -> int | None:
        """The index a list dropdown's value names ("3. ..." -> 2), None for its first entry
        (nothing picked), no map, or an index beyond the ``n`` rows it lists now."""
        value = str(ui.handles[key].value)
        if self.session is None or value == none:
            return None
        k = int(value.split(".", 1)[0]) - 1
        return k if 0 <= k < n else None

    def _on_region(self, client: viser.ClientHandle) -> None:
        ui = self._ui(client)
        s = self.session
        k = None if s is None else self._picked(ui, "where", NO_REGION, len(s.regions()))
        if s is None or k is None:
            return
        ids = s.flagged_patches_of_region(k)
        if ids.size == 0:
            self._notify(ui, "Nothing to select", "No flagged patch has most of its points in that place: its "
                         "flagged points lie in patches that reach beyond it.", color="yellow")
            return
        self._select_and_fly(client, ids)
        from mapquality.regions import describe as describe_region

        self._notify(ui, f"Place {k + 1}", describe_region(s.regions()[k]), color="blue")

    def _on_scan(self, client: viser.ClientHandle) -> None:
        ui = self._ui(client)
        s = self.session
        summary = None if s is None else s.scan_summary()
        k = None if summary is None else self._picked(ui, "scan", NO_SCAN, len(summary["scans"]))
        if s is None or summary is None or k is None:
            return
        row = summary["scans"][k]
        ids = s.flagged_patches_of_scan(row["scan"])
        what = scan_word(summary["field"])
        if ids.size == 0:
            self._notify(ui, "Nothing to select", f"No flagged patch is mostly from {what} {row['scan']}: its "
                         "flagged points lie in patches built from other scans too.", color="yellow")
            return
        self._select_and_fly(client, ids)
        # the scan in words, as classify says it
        self._notify(ui, f"{what.capitalize()} {row['scan']}",
                     describe_scans({**summary, "scans": [row]})[1].strip(), color="blue")

    def _select_and_fly(self, client: viser.ClientHandle, ids: np.ndarray) -> None:
        """Select the patches ``ids`` and fly to where they all are (the When and Scan lists)."""
        s = self.session
        if s is None:
            return
        self._select(client, ids.tolist(), "replace")
        ps = s.prepared.patches
        lo, hi = ps.bbox_min[ids].min(axis=0), ps.bbox_max[ids].max(axis=0)
        self._fly_to(client, (lo + hi) / 2.0, max(1.5 * float(np.max(hi - lo)), 4.0))

    def _on_window(self, client: viser.ClientHandle) -> None:
        ui = self._ui(client)
        s = self.session
        windows = [] if s is None else s.time_windows()
        k = self._picked(ui, "when", NO_WINDOW, len(windows))
        if s is None or k is None:
            return
        ids = s.patches_built_in(windows[k])
        if ids.size == 0:
            self._notify(ui, "Nothing to select", "No flagged patch was mostly built in that window: its "
                         "points are spread over patches built at other times too.", color="yellow")
            return
        self._select_and_fly(client, ids)
        # the window in words: its share, which side is odd, a loop's other end
        from mapquality.timeline import describe

        self._notify(ui, f"Window {k + 1}", describe(windows[k]))

    # ================================================================ view
    def _on_view(self, client: viser.ClientHandle) -> None:
        ui = self._ui(client)
        ui.mode = str(ui.handles["mode"].value)
        ui.show = str(ui.handles["show"].value)
        s = self.session
        if s is not None and ui.cloud is not None:
            ui.colors = self._colors_for(ui, s)
            ui.cloud.colors = ui.colors.copy()  # viser compares with what it holds: never share
            self._update_legend(ui)

    def _on_size(self, client: viser.ClientHandle) -> None:
        ui = self._ui(client)
        s = self.session
        if s is not None and ui.cloud is not None:
            ui.cloud.point_size = self._point_size(s, ui)
            for handle in (ui.sel_cloud, ui.copy_cloud):
                if handle is not None:
                    handle.point_size = 1.6 * self._point_size(s, ui)

    def _on_show_copy(self, client: viser.ClientHandle) -> None:
        ui = self._ui(client)
        with client.atomic():
            self._update_selection_cloud(ui)
        self._update_panel(ui)

    # ================================================================ models
    def _model_markdown(self) -> str:
        if self.model is None:
            return "**Model:** none yet: label patches of every class and retrain."
        prov = getattr(self.model, "provenance", {}) or {}
        src = self.model_path.name if self.model_path is not None else "in memory"
        lines = [f"**Model v{self.model.version}** ({src})"]
        if "trained_at" in prov:
            labelled = prov.get("labelled_patches")
            n_lab = sum(int(v) for v in labelled.values()) if isinstance(labelled, dict) else None
            lines.append(f"trained {prov['trained_at']} on {n_lab:,} labelled patches (of {prov.get('n_patches', '?'):,} "
                         "in its maps)" if n_lab is not None and isinstance(prov.get("n_patches"), int) else
                         f"trained {prov['trained_at']} on {prov.get('n_patches', '?')} patches")
        r = self.last_retrain
        if r is not None:
            ev = r.evaluation
            lines.append(
                f"\n**Spatial-block validation** ({self.n_folds} folds, {r.n_validated} labelled patches): "
                f"accuracy {_pct(ev.get('accuracy'))}, balanced {_pct(ev.get('balanced_accuracy'))} · "
                f"**{r.n_changed} predictions changed** · {r.seconds:.1f} s")
            if r.before is not None:
                b = r.before
                lines.append(
                    f"\nthe model before, on the same patches: accuracy {_pct(b.get('accuracy'))}, "
                    f"balanced {_pct(b.get('balanced_accuracy'))}"
                    + _verdict(b.get("balanced_accuracy"), ev.get("balanced_accuracy"), r.n_validated))
            lines.append("\n| class | precision | recall | support |\n|---|---:|---:|---:|")
            for name, pc in (ev.get("per_class") or {}).items():
                lines.append(f"| {name} | {_pct(pc.get('precision'))} | {_pct(pc.get('recall'))} | {pc.get('support', '')} |")
            lines.extend(f"\n_{n}_" for n in r.notices)
        return "\n".join(lines)

    def _models_dir(self) -> Path:
        s = self.session
        base = s.map_path if s is not None else self.work_dir / "map"
        d = base.with_name(base.name + ".models")
        d.mkdir(parents=True, exist_ok=True)
        return d

    def _extra_maps(self, text: str) -> list[tuple[Any, np.ndarray]]:
        from mapquality.io import read_map
        from mapquality.pipeline import prepare

        out = []
        for part in [p.strip() for p in text.split(",") if p.strip()]:
            pm = read_map(Path(part), units=self.units)
            lab = labels_of(Path(part), pm)  # hand labels over the file's, as `mapquality train`
            if lab is None:
                raise MapQualityError(f"extra map {part} has no labels: expected a 'label' field or a label sidecar")
            out.append((prepare(pm, self._config()), lab))
        return out

    def _on_retrain(self, client: viser.ClientHandle) -> None:
        ui = self._ui(client)
        if self.busy:
            self._notify(ui, "Busy", f"wait for {self.busy} to finish", color="yellow")
            return
        self.busy = "retrain"
        self._set_buttons_disabled(True)
        extra_text = str(ui.handles["extra"].value)
        self._worker(self._retrain_job, ui, extra_text, bool(ui.handles["prior"].value), name="retrain")

    def retrain_now(self, extra_text: str = "", ui: ClientUI | None = None,
                    prior: bool | None = None) -> RetrainResult | None:
        """Retrain synchronously (the button runs this in a worker thread). None if it failed.
        ``prior``: also learn from the synthetic maps (None = the server's ``prior``)."""
        self.busy = "retrain"
        try:
            return self._retrain_job(ui, extra_text, self.prior if prior is None else prior)
        finally:
            self.busy = ""

    def _retrain_job(self, ui: ClientUI | None, extra_text: str, prior: bool = False) -> RetrainResult | None:
        s = self.session
        path: Path | None = None

        def apply(model: Any, prediction: Any) -> None:
            """The final model exists: save it, swap it in and recolour before validation runs."""
            if s is None:
                return
            nonlocal path
            path = self._models_dir() / f"model_v{model.version}.json"
            model.save(path)
            _record_model_in_use(path.parent, path.name)
            with self._lock:
                self.model, self.model_path = model, path
                self.model_history.append((model, path))
                s.prediction = prediction
                self.last_retrain = None
                self.notices = [n for n in self.notices if not n.startswith("No model")]
                self.map_notices = list(prediction.notices)
            self._recolour_all()
            for u in list(self._uis.values()):
                self._update_notices(u)
            self._set_status(f"Retraining: model v{model.version} applied; validating on spatial blocks…", 30)

        try:
            if s is None:
                raise MapQualityError("no map loaded")
            self._set_status("Retraining: reading extra maps…", 2)
            extra = self._extra_maps(extra_text)
            synthetic: list[str] = []
            prior_note = ""
            if prior:
                self._set_status("Retraining: preparing the synthetic maps (once, ~10 s)…", 2)
                made = self.prior_training()
                # they steady a retrain on few labels; once the user's labels outnumber theirs
                # they would only dilute them (and slow every fold)
                n_own = int((s.patch_hand_labels() > 0).sum()) + sum(
                    int((pm.point_labels_to_patch(lab) > 0).sum()) for pm, lab in extra)
                n_prior = sum(int((pm.point_labels_to_patch(lab) > 0).sum()) for pm, lab in made)
                if n_own < n_prior:
                    extra = [*extra, *made]
                    synthetic = self.prior_names()
                    prior_note = (f"learnt beside the {len(made)} synthetic maps ({n_prior:,} patches; "
                                  f"your labelled patches: {n_own:,})")
                else:
                    prior_note = (f"the synthetic maps were left out: your {n_own:,} labelled patches "
                                  f"outnumber their {n_prior:,}")
            from mapquality.pipeline import trained_on_aerial

            version = 1 + max([self.model.version if self.model is not None else 0,
                               *[_version_of(p) for p in self._models_dir().glob("model_v*.json")]])
            names = {"fit": "fitting the new model", "predict": "predicting this map",
                     "validate": "validating on spatial blocks"}

            def prog(stage: str, frac: float) -> None:
                self._set_status(f"Retraining: {names.get(stage, stage)}…", 3 + 96 * float(frac))

            old = s.prediction.patch_pred if s.prediction is not None else None
            result = retrain(s.prepared, s.store.labels, old, extra=extra, config=self._config(),
                             n_folds=self.n_folds, progress=prog, on_fitted=apply, keep_stage2_of=self.model,
                             provenance={"version": version, "trained_from": "inspector",
                                         **({"platform": "aerial"} if trained_on_aerial(self.model) else {}),
                                         "label_maps": [str(s.map_path), *[e for e in extra_text.split(",") if e.strip()],
                                                        *synthetic]})
        except (MapQualityError, OSError) as exc:
            self._set_status(self._with_map(f"retrain failed: {exc}"), 0)
            if ui is not None:
                self._notify(ui, "Retrain failed", str(exc), color="red")
            return None
        finally:
            self.busy = ""
            self._set_buttons_disabled(False)
        if prior_note:
            result.notices.insert(0, prior_note)
        with self._lock:
            self.last_retrain = result
        self.timings["last_retrain_s"] = result.seconds
        self.timings["last_retrain_fit_s"] = result.fit_seconds
        fig = confusion_figure(result.evaluation)
        for u in list(self._uis.values()):
            self._show_metrics(u, fig)
        self._set_status(self._with_map(f"retrained: model v{version} saved as {path.name if path else '?'} "
                                        f"({result.seconds:.1f} s; applied after {result.fit_seconds:.1f} s)"), 100)
        return result

    def _show_metrics(self, ui: ClientUI, fig: Any) -> None:
        ui.handles["metrics"].content = self._model_markdown()
        ui.handles["revert"].disabled = len(self.model_history) < 2
        holder = ui.handles["plot_holder"]
        holder.visible = fig is not None
        if fig is None:
            return
        if "plot" in ui.handles:
            ui.handles["plot"].figure = fig
        else:
            with holder:
                ui.handles["plot"] = ui.client.gui.add_plotly(fig, aspect=1.1, config={"displayModeBar": False})

    def _on_revert(self, client: viser.ClientHandle) -> None:
        s = self.session
        if len(self.model_history) < 2 or s is None:
            return
        with self._lock:
            self.model_history.pop()
            self.model, self.model_path = self.model_history[-1]
            self.last_retrain = None
            s.prediction = self.model.predict(s.prepared)
            # a restart keeps to it (it adopted the newest retrained model again)
            folder = self._models_dir()
            retrained = self.model_path is not None and self.model_path.parent == folder
            _record_model_in_use(folder, self.model_path.name if retrained and self.model_path else "")
        self._recolour_all()
        for u in list(self._uis.values()):
            self._show_metrics(u, None)
        self._set_status(self._with_map(f"reverted to model v{self.model.version}"), 100)

    # ================================================================ files
    def _on_upload(self, client: viser.ClientHandle, uploaded: Any) -> None:
        ui = self._ui(client)
        name = Path(str(getattr(uploaded, "name", "upload"))).name or "upload"
        content = getattr(uploaded, "content", b"")
        if self.busy:
            self._notify(ui, "Busy", f"wait for {self.busy} to finish", color="yellow")
            return
        if len(content) > self.upload_limit_bytes:
            self._notify(ui, "Upload refused", f"{name} is {_size(len(content))}; the limit is "
                         f"{_size(self.upload_limit_bytes)}. The current map is unchanged.", color="red")
            return
        if not name.lower().endswith(MAP_SUFFIXES):
            self._notify(ui, "Upload refused", f"expected a map file ({', '.join(MAP_SUFFIXES)}), found {name}", color="red")
            return
        from mapquality.io import read_map

        updir = self.work_dir / "uploads"
        updir.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".upload-", suffix=Path(name).suffix, dir=updir)
        with os.fdopen(fd, "wb") as fh:
            fh.write(content)
        try:
            pmap = read_map(Path(tmp), units=self.units)
        except Exception as exc:  # any unreadable file: tell the user, keep the current map
            os.unlink(tmp)
            msg = str(exc) if isinstance(exc, MapQualityError) else f"{type(exc).__name__}: {exc}"
            # the user's file name, not the server's temporary file
            msg = msg.replace(tmp, name).removeprefix(f"{name}: ")
            self._notify(ui, "Could not open upload", f"{name}: {msg}. The current map is unchanged.", color="red")
            return
        dest = _upload_place(updir, name, content)
        if dest.exists():  # this very file uploaded before: its labels are next to it
            os.unlink(tmp)
        else:
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp, dest)
        self._notify(ui, "Opening upload", f"{name}: {pmap.n_points:,} points", color="blue")
        self._worker(self._load, dest, pmap, name="load")

    def summary_lines(self) -> list[str]:
        """The current classification in words, as ``classify`` prints it, and its notes (for the
        exported page); empty before the first prediction."""
        from mapquality.pipeline import rank_suspicious, report
        from mapquality.summary import classification_lines

        s = self.session
        if s is None or s.prediction is None or self.model is None:
            return []
        rep = report(s.prepared, s.prediction, self.model)
        flagged = [rep["patches"][p] for p in rank_suspicious(s.prediction, s.prepared.patches)]
        return [*classification_lines(rep, flagged), *(f"note: {n}" for n in rep["notices"])]

    def labelled_map_suffix(self) -> str:
        """The download's format: LAZ for a map read from LAS / LAZ (its header -- coordinate
        system, scales, point format -- and every dimension kept), PCD for a PCD map, binary PLY
        otherwise."""
        s = self.session
        ext = "" if s is None else s.map_path.suffix.lower()
        return ".laz" if ext in (".las", ".laz") else ".pcd" if ext == ".pcd" else ".ply"

    def labelled_map_bytes(self) -> bytes:
        """The current map with DESIGN fields label (the hand labels, and the file's own label
        where a point has none), pred, patch, confidence, in :meth:`labelled_map_suffix`'s
        format."""
        from mapquality.io import write_map

        s = self.session
        if s is None:
            raise MapQualityError("no map loaded")
        n = s.prepared.pmap.n_points
        pred = s.prediction
        # the hand labels over the file's own labels, point by point (as `mapquality train` reads
        # them): a point nobody labelled here keeps the label the file gave it; with what another
        # inspector on this map has saved since taken over first
        if s.store.refresh():
            self._recolour_all()
        own = s.prepared.pmap.fields.get("label")
        hand = s.store.labels
        pm = s.prepared.pmap.with_fields(
            label=hand if own is None else np.where(hand > 0, hand, own),
            pred=pred.point_pred if pred is not None else np.zeros(n, np.uint8),
            patch=s.prepared.patches.assignment,
            confidence=pred.point_confidence if pred is not None else np.zeros(n, np.float32),
        )
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / f"map{self.labelled_map_suffix()}"
            write_map(out, pm)
            return out.read_bytes()

    def _on_download(self, client: viser.ClientHandle, key: str) -> None:
        ui = self._ui(client)
        s = self.session
        if s is None:
            return
        stem = s.map_path.stem
        try:
            if key == "dl_map":
                client.send_file_download(f"{stem}_labelled{self.labelled_map_suffix()}", self.labelled_map_bytes())
            elif key == "dl_model":
                if self.model is None:
                    raise MapQualityError("no model yet: retrain first")
                client.send_file_download(f"{stem}_model_v{self.model.version}.json",
                                          json.dumps(self.model.to_json(), indent=1).encode())
            elif key == "dl_labels":
                s.store.save()  # (takes over another inspector's labels first)
                client.send_file_download(sidecar_path(s.map_path).name, sidecar_path(s.map_path).read_bytes())
            elif key == "dl_html":
                colors = self._colors_for(ui, s)
                page = export_html(s.display_xyz, colors, title=f"{s.map_path.name} — {ui.mode}",
                                         summary=self.summary_lines())
                client.send_file_download(f"{stem}_scene.html", page.encode())
        except (MapQualityError, OSError) as exc:
            self._notify(ui, "Download failed", str(exc), color="red")


def _same_bytes(a: Path, b: Path) -> bool:
    import filecmp

    try:
        return a.stat().st_size == b.stat().st_size and filecmp.cmp(a, b, shallow=False)
    except OSError:
        return False


def _upload_place(updir: Path, name: str, content: bytes) -> Path:
    """Where an upload is kept: a folder of its own per content (the first 16 hex digits of its
    SHA-256), so an upload of another file under the same name -- refused or not -- never
    replaces a map whose labels are kept beside it, and the same file uploaded again finds its
    labels. (An identical file kept directly in ``updir`` by an earlier version is used as it is.)"""
    import hashlib

    legacy = updir / name
    if legacy.is_file() and legacy.stat().st_size == len(content) and legacy.read_bytes() == content:
        return legacy
    return updir / hashlib.sha256(content).hexdigest()[:16] / name


def _kept_copy(src: Path, copies: Path) -> Path:
    """A copy of ``src`` (in a read-only folder) to keep labels beside: one per file *and*
    version (its path, size and modification time), so two maps of the same name in different
    folders, or a map changed since, never share a copy and its labels. An identical copy made
    by an earlier version directly in the work folder is used as it is."""
    import hashlib

    legacy = copies.parent / src.name
    if legacy.is_file() and _same_bytes(src, legacy):
        return legacy
    st = src.stat()
    tag = hashlib.sha256(f"{src}\0{st.st_size}\0{st.st_mtime_ns}".encode()).hexdigest()[:16]
    dest = copies / tag / src.name
    if not dest.exists():
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}.partial")
        shutil.copyfile(src, tmp)
        os.replace(tmp, dest)
    return dest


def _check_memory(n_points: int, name: str) -> None:
    """Refuse, with what to do instead, a map whose preparation cannot fit in the free memory even
    one step after the other (the inspector does not tile; being killed would lose the session)."""
    from mapquality.memory import SERIAL_BYTES_PER_POINT, available_memory_bytes, format_bytes

    avail = available_memory_bytes()
    need = n_points * SERIAL_BYTES_PER_POINT
    if avail is not None and need > avail:
        raise MapQualityError(
            f"its {n_points:,} points need about {format_bytes(need)} to prepare and {format_bytes(avail)} is free: "
            f"classify it in tiles instead ('mapquality classify {name} --tile 100 --html {Path(name).stem}.html' "
            "and open the page)")


#: The file beside a map's retrained models that names the one in use ("" for the model the
#: inspector was started with), so that a Revert outlives a restart.
MODEL_IN_USE = "in_use.json"


def _model_in_use(folder: Path) -> str | None:
    """The name of the model a map's inspector used last (``""``: the one it starts with), or None
    when nothing was recorded (an unreadable record counts as none)."""
    try:
        name = json.loads((folder / MODEL_IN_USE).read_text())["model"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return name if isinstance(name, str) else None


def _record_model_in_use(folder: Path, name: str) -> None:
    from mapquality.pipeline import write_text_atomic

    try:
        write_text_atomic(folder / MODEL_IN_USE, json.dumps({"model": name}))
    except OSError as exc:  # a read-only folder: the next start takes the newest model, as before
        logger.warning("could not record the model in use in %s: %s", folder, exc)


def _verdict(before: float | None, after: float | None, n: int) -> str:
    """How the retrain's balanced accuracy compares with the model's before, on ``n`` patches:
    a difference under ``1 / sqrt(n)`` (about two standard errors of a share of ``n``) is within
    what that many patches can tell apart, and is said so rather than called better or worse."""
    if before is None or after is None or n < 1:
        return ""
    tol = 1.0 / math.sqrt(n)
    if before - after > tol:
        return " — **better than the retrain**: label more (a second map helps most) or revert"
    if after - before > tol:
        return " — the retrain is better"
    return f" — the same within what {n} patches can tell apart (±{100 * tol:.0f} points)"


def _pct(x: Any) -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return "–"
    return f"{100 * v:.0f} %" if np.isfinite(v) else "–"


def _size(n: int) -> str:
    """A byte count for people: 512 B, 3.4 kB, 12 MB."""
    if n < 1000:
        return f"{n} B"
    if n < 10**6:
        return f"{n / 1e3:.1f} kB"
    return f"{n / 1e6:.0f} MB"


def _version_of(path: Path) -> int:
    try:
        return int(path.stem.rsplit("_v", 1)[1])
    except (IndexError, ValueError):
        return 0


def home_view(points_xyz: np.ndarray, fov_rad: float = np.deg2rad(50.0)) -> tuple[np.ndarray, np.ndarray, float]:
    """The default camera: from the south-west, 50 degrees above the horizon, the whole map in view.

    Bounds are the 0.5 / 99.5 percentiles of the points (stray points do not shrink the map); the
    distance puts the bounding sphere of those bounds inside the field of view.

    Args:
        points_xyz: (N, 3) float metres.
        fov_rad: the camera's narrower field of view, radians.

    Returns:
        (3,) camera position, (3,) look-at point, and the largest extent of the bounds (metres).
    """
    pts = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] == 0:
        return np.array([0.0, -10.0, 10.0]), np.zeros(3), 1.0
    sample = pts[:: max(1, pts.shape[0] // 200_000)]
    lo, hi = np.percentile(sample, 0.5, axis=0), np.percentile(sample, 99.5, axis=0)
    centre = (lo + hi) / 2
    ext = float(np.max(hi - lo)) or 1.0
    radius = 0.5 * float(np.linalg.norm(hi - lo)) or 1.0
    dist = 1.2 * radius / np.sin(fov_rad / 2)
    az, el = np.deg2rad(-120.0), np.deg2rad(50.0)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return centre + dist * direction, centre, ext


def confusion_figure(evaluation: dict[str, Any]) -> Any:
    """A plotly heatmap of the 3x3 validation confusion matrix (rows truth, columns prediction)."""
    import plotly.graph_objects as go

    cm = np.asarray(evaluation.get("confusion", np.zeros((3, 3))), dtype=np.int64)
    names = [LABEL_SHORT_NAMES[c] for c in (1, 2, 3)]
    fig = go.Figure(go.Heatmap(z=cm, x=names, y=names, colorscale="Blues", showscale=False,
                               text=cm, texttemplate="%{text}", hovertemplate="truth %{y}<br>pred %{x}: %{z}<extra></extra>"))
    fig.update_layout(margin=dict(l=80, r=10, t=30, b=60), title=dict(text="validation (patches)", x=0.5),
                      xaxis_title="predicted", yaxis_title="truth", yaxis_autorange="reversed", height=300)
    return fig


def run_server(
    map_path: Path | None,
    model_path: Path | None,
    host: str = "127.0.0.1",
    port: int = 8080,
    *,
    block: bool = True,
    work_dir: Path | None = None,
    sigma_m: float | None = None,
    prior: bool = True,
    units: str = "auto",
    pmap: Any = None,
) -> InspectorServer:
    """Start the inspector; with ``block`` serve until Ctrl-C, else return the running server.
    ``sigma_m``: the sensor's range noise (metres) for every map it loads, else estimated;
    ``prior``: see :class:`InspectorServer`; ``units``: the maps' coordinate unit (``auto``, ``m``,
    ``ft``, ``us-ft``: :func:`mapquality.io.read_map`); ``pmap``: ``map_path`` already read
    (the command line reads it first, to refuse a map it cannot read before serving)."""
    srv = InspectorServer(map_path, model_path, host, port, work_dir=work_dir, sigma_m=sigma_m, prior=prior,
                          units=units, pmap=pmap)
    srv.announce = block
    logger.info("inspector at http://%s:%d", host, srv.port)
    if block:  # the command line: say where, and when the port asked for was taken
        taken = f" (port {port} is in use)" if srv.port != port else ""
        print(f"mapquality: the inspector is at http://{host}:{srv.port}{taken}; Ctrl-C stops it",
              file=sys.stderr, flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            srv.stop()
    return srv


__all__ = ["LABEL_COLORS", "InspectorServer", "bundled_sample_map", "confusion_figure", "run_server"]
