"""The inspector driven by a real (headless) chromium, acting as a user.

Needs Debian's /usr/bin/chromium and the Python playwright package; never runs ``playwright install``.
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = [pytest.mark.browser, pytest.mark.slow]

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
SHOTS = Path(tempfile.gettempdir()) / "mapquality_inspector_screenshots"  # look at them after a run

if not Path(CHROMIUM).exists():
    pytest.skip("Debian chromium (/usr/bin/chromium) is not installed", allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (Python) is not installed")
pytest.importorskip("mapquality.pipeline", reason="needs the library pipeline (mapquality.pipeline)")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_server import copied_wall_map, free_port, tiny_map


def wait_for(cond: Callable[[], Any], timeout: float = 20.0, what: str = "condition") -> Any:
    t0 = time.time()
    while time.time() - t0 < timeout:
        v = cond()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from app.server import run_server

    d = tmp_path_factory.mktemp("inspector")
    server = run_server(tiny_map(d / "tiny.ply"), None, port=free_port(), block=False, work_dir=d / "work")
    assert server.wait_ready(120), server.status_text
    yield server
    server.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def open_page(browser: Any, srv: Any) -> tuple[Any, Any]:
    """A new tab on the inspector; returns (page, its server-side ClientUI) once the map is shown."""
    before = set(srv._uis)
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(f"http://127.0.0.1:{srv.port}/")
    page.wait_for_selector("canvas", timeout=30_000)
    ui = wait_for(lambda: next((u for k, u in srv._uis.items() if k not in before and u.cloud is not None), None),
                  30, "the client to connect")
    page.get_by_text("points ·").first.wait_for(timeout=30_000)
    wait_for(lambda: _camera_ready(ui), 30, "the client camera")
    return page, ui


def _camera_ready(ui: Any) -> bool:
    try:
        return ui.client.camera.image_height > 0 and np.linalg.norm(ui.client.camera.position) > 0
    except AssertionError:
        return False


def click_patch(page: Any, srv: Any, ui: Any, modifiers: list[str] | None = None) -> int:
    """Click, on the canvas, the displayed point nearest the camera; returns the patch it belongs to."""
    from app.picking import project_points

    s = srv.session
    cam = srv.camera_state(ui.client)
    uv, depth = project_points(s.display_xyz, cam)
    ok = (s.display_patch >= 0) & (depth > 0) & np.all((uv > 0.2) & (uv < 0.8), axis=1)
    # the floor patch in the middle of the view, at a point facing the camera
    cand = np.flatnonzero(ok)
    k = cand[np.argmin(np.linalg.norm(uv[cand] - 0.5, axis=1))]
    box = page.locator("canvas").first.bounding_box()
    x, y = box["x"] + uv[k, 0] * box["width"], box["y"] + uv[k, 1] * box["height"]
    for m in modifiers or []:
        page.keyboard.down(m)
    page.mouse.click(x, y)
    for m in modifiers or []:
        page.keyboard.up(m)
    return int(s.display_patch[k])


def patch_labels(srv: Any, p: int) -> set[int]:
    s = srv.session
    return set(np.unique(s.store.labels[s.prepared.patches.indices(p)]).tolist())


def test_load_select_label_undo_reload(browser: Any, srv: Any) -> None:
    page, ui = open_page(browser, srv)
    assert page.locator("canvas").count() >= 1
    assert page.get_by_text("plausible").count() >= 1
    p = click_patch(page, srv, ui)
    wait_for(lambda: ui.selection == [p], 15, f"patch {p} to be selected")
    page.get_by_text(f"Patch {p}").first.wait_for(timeout=10_000)
    SHOTS.mkdir(exist_ok=True)
    page.screenshot(path=str(SHOTS / "selected.png"))

    colours_before = np.array(ui.cloud.colors).copy()
    page.get_by_role("button", name="Local error").click()
    wait_for(lambda: patch_labels(srv, p) == {2}, 15, "the label to land")
    sidecar = srv.session.map_path.with_name(srv.session.map_path.name + ".labels.npz")
    with np.load(sidecar) as z:
        assert np.all(z["labels"][srv.session.prepared.patches.indices(p)] == 2)
    mask = srv.session.display_patch == p
    wait_for(lambda: np.all(np.array(ui.cloud.colors)[mask] == [220, 40, 40]), 10, "the new colours")
    assert not np.array_equal(np.array(ui.cloud.colors), colours_before)
    page.screenshot(path=str(SHOTS / "labelled.png"))

    page.get_by_role("button", name="Undo").click()
    wait_for(lambda: patch_labels(srv, p) == {0}, 15, "undo")
    # what the user sees follows: the patch's colours as before the label, then red again
    wait_for(lambda: np.array_equal(np.array(ui.cloud.colors)[mask], colours_before[mask]), 10, "undone colours")
    page.get_by_role("button", name="Redo").click()
    wait_for(lambda: patch_labels(srv, p) == {2}, 15, "redo")
    wait_for(lambda: np.all(np.array(ui.cloud.colors)[mask] == [220, 40, 40]), 10, "redone colours")

    page.reload()
    page.wait_for_selector("canvas", timeout=30_000)
    page.get_by_text("points ·").first.wait_for(timeout=30_000)
    assert patch_labels(srv, p) == {2}
    # the legend of the reloaded page counts the hand-labelled patch
    page.get_by_text("local error").first.wait_for(timeout=10_000)
    legend = page.locator("table").first.inner_text()
    assert "local error" in legend and "1" in legend
    page.close()


def test_two_pages_see_each_others_labels(browser: Any, srv: Any) -> None:
    a, ua = open_page(browser, srv)
    b, ub = open_page(browser, srv)
    p = click_patch(a, srv, ua)
    wait_for(lambda: ua.selection == [p], 15, "selection in page A")
    a.get_by_role("button", name="Loop closure").click()
    wait_for(lambda: patch_labels(srv, p) == {3}, 15, "the label from page A")
    mask = srv.session.display_patch == p
    wait_for(lambda: np.all(np.array(ub.cloud.colors)[mask] == [30, 170, 60]), 10, "page B's colours")
    b.get_by_text("loop closure").first.wait_for(timeout=10_000)
    a.close()
    b.close()


def test_garbage_upload_keeps_server(browser: Any, srv: Any, tmp_path: Path) -> None:
    page, ui = open_page(browser, srv)
    before = srv.session
    labels_before = before.store.labels
    sidecar = before.map_path.with_name(before.map_path.name + ".labels.npz")
    sidecar_before = sidecar.read_bytes() if sidecar.exists() else b""
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"this is not a point cloud\x00\x01\x02" * 10)
    page.get_by_text("Files").first.click()
    page.locator("input[type=file]").first.set_input_files(str(junk))
    page.get_by_text("Could not open upload").first.wait_for(timeout=20_000)
    page.screenshot(path=str(SHOTS / "bad_upload.png"))
    # the message names the user's file, not the server's temporary copy of it
    page.get_by_text("junk.ply: not a").first.wait_for(timeout=5_000)
    assert page.get_by_text(".upload-").count() == 0
    assert srv.session is before
    # over the size limit: refused before it is read
    limit = srv.upload_limit_bytes
    srv.upload_limit_bytes = 100
    big = tmp_path / "big.ply"
    big.write_bytes(b"ply\n" + b"\x00" * 400)
    try:
        page.locator("input[type=file]").first.set_input_files(str(big))
        page.get_by_text("Upload refused").first.wait_for(timeout=20_000)
        page.get_by_text("the limit is").first.wait_for(timeout=5_000)
    finally:
        srv.upload_limit_bytes = limit
    assert srv.session is before
    np.testing.assert_array_equal(srv.session.store.labels, labels_before)
    assert (sidecar.read_bytes() if sidecar.exists() else b"") == sidecar_before
    assert not list((srv.work_dir / "uploads").glob("*junk*")) and not list((srv.work_dir / "uploads").glob("big*"))
    page.close()
    page2, _ = open_page(browser, srv)  # the server still serves
    page2.close()


def test_next_suspicious_flies_to_a_flagged_patch(browser: Any, srv: Any) -> None:
    import dataclasses

    s = srv.session
    before = s.prediction
    pred = np.asarray(before.patch_pred).copy()
    pred[:] = 1
    hand = s.patch_hand_labels()
    target = int(np.flatnonzero(hand == 0)[0])  # an unlabelled patch, flagged for this test
    pred[target] = 2
    s.prediction = dataclasses.replace(before, patch_pred=pred)
    try:
        page, ui = open_page(browser, srv)
        cam0 = np.array(ui.client.camera.position)
        page.get_by_role("button", name="Next suspicious").click()
        wait_for(lambda: ui.selection == [target], 15, f"patch {target} to be selected")
        page.get_by_text(f"Patch {target}").first.wait_for(timeout=10_000)
        wait_for(lambda: np.linalg.norm(np.array(ui.client.camera.position) - cam0) > 1e-3, 10, "the camera to fly")
        page.get_by_role("button", name="Next suspicious").click()  # it was the only one
        page.get_by_text("Every flagged patch is hand-labelled or visited.").first.wait_for(timeout=10_000)
        page.close()
    finally:
        s.prediction = before


def test_the_when_list_selects_the_data_of_a_window_and_flies_there(browser: Any, srv: Any) -> None:
    import dataclasses

    s = srv.session
    pm = s.prepared
    before, times = s.prediction, pm.pmap.times_s
    a = pm.patches.assignment
    table = np.unique(a[(times >= 300) & (a >= 0)])  # the table top, built last
    on_table = np.isin(a, table)
    t = times.copy()
    t[on_table] = 300.0 + 5.0 * np.argsort(np.argsort(t[on_table])) / on_table.sum()  # in 5 s
    pred = np.ones(pm.n_patches, dtype=np.uint8)
    pred[table] = 2
    point_pred = np.where(a >= 0, pred[np.maximum(a, 0)], 0).astype(np.uint8)
    pm.pmap.times_s = t
    s.prediction = dataclasses.replace(before, patch_pred=pred, point_pred=point_pred)
    try:
        page, ui = open_page(browser, srv)
        cam0 = np.array(ui.client.camera.position)
        page.locator("input[value='(pick a time window)']").first.click()
        page.get_by_role("option", name="1. local error 300.0-305.0 s").first.click()
        wait_for(lambda: sorted(ui.selection) == sorted(table.tolist()), 15, "the window's patches to be selected")
        wait_for(lambda: np.linalg.norm(np.array(ui.client.camera.position) - cam0) > 1e-3, 10, "the camera to fly")
        page.screenshot(path=str(SHOTS / "when.png"))
        page.close()
    finally:
        pm.pmap.times_s = times
        s.prediction = before


def test_retrain_and_revert_with_a_window_picked_finish(browser: Any, srv: Any) -> None:
    """A pick in the When list, then Retrain and Revert: each new prediction's list replaces the
    dropdown's options, which fired its callback with no client and failed both half way (the
    map recoloured, the panel naming the model before, the status "retrain failed")."""
    import dataclasses

    s = srv.session
    pm = s.prepared
    before, times = s.prediction, pm.pmap.times_s
    a = pm.patches.assignment
    table = np.unique(a[(times >= 300) & (a >= 0)])
    on_table = np.isin(a, table)
    t = times.copy()
    t[on_table] = 300.0 + 5.0 * np.argsort(np.argsort(t[on_table])) / on_table.sum()
    pred = np.ones(pm.n_patches, dtype=np.uint8)
    pred[table] = 2
    pm.pmap.times_s = t
    s.prediction = dataclasses.replace(before, patch_pred=pred,
                                       point_pred=np.where(a >= 0, pred[np.maximum(a, 0)], 0).astype(np.uint8))
    model_before = srv.model_path
    try:
        page, ui = open_page(browser, srv)
        page.locator("input[value='(pick a time window)']").first.click()
        page.get_by_role("option", name="1. local error 300.0-305.0 s").first.click()
        wait_for(lambda: sorted(ui.selection) == sorted(table.tolist()), 15, "the window's patches to be selected")
        big = np.argsort(-pm.patches.n_points)
        srv.relabel([int(big[0]), int(big[3])], 1, client="test")
        srv.relabel([int(big[1]), int(big[2])], 2, client="test")
        page.get_by_text("Train").first.click()
        page.get_by_role("button", name="Retrain from hand labels").click()
        wait_for(lambda: srv.model_path != model_before and not srv.busy, 90, "the retrain to finish")
        assert "failed" not in srv.status_text, srv.status_text
        page.get_by_text(f"Model v{srv.model.version}").first.wait_for(timeout=10_000)
        page.get_by_role("button", name="Revert").first.click()
        wait_for(lambda: srv.model_path == model_before and not srv.busy, 60, "the revert to finish")
        assert "failed" not in srv.status_text, srv.status_text
        page.close()
    finally:
        pm.pmap.times_s = times


def test_retrain_shows_confusion_matrix(browser: Any, srv: Any) -> None:
    page, ui = open_page(browser, srv)
    s = srv.session
    big = np.argsort(-s.prepared.patches.n_points)
    srv.relabel([int(big[0]), int(big[3])], 1, client="test")
    srv.relabel([int(big[1]), int(big[2])], 2, client="test")
    page.get_by_text("Train").first.click()
    page.get_by_role("button", name="Retrain from hand labels").click()
    page.locator(".js-plotly-plot").first.wait_for(timeout=60_000)
    page.get_by_text("predictions changed").first.wait_for(timeout=10_000)
    page.get_by_text("the model before, on the same patches").first.wait_for(timeout=10_000)
    page.screenshot(path=str(SHOTS / "retrained.png"))
    assert srv.model is not None and srv.model_path is not None and srv.model_path.exists()
    page.close()



def test_a_clicked_patch_shows_its_copy_and_the_view_tab_hides_it(browser: Any, tmp_path: Path) -> None:
    """On a map with a wall built twice 30 cm apart, clicking the wall (or its copy, whichever the
    click meets first) draws the other in magenta and says so in the panel; unticking *Show the
    copy* in the View tab takes it away; the Scan list selects the flagged data of a scan."""
    from app.picking import project_points
    from app.server import run_server

    server = run_server(copied_wall_map(tmp_path / "copied.ply"), None, port=free_port(), block=False,
                        work_dir=tmp_path / "work", prior=False)
    try:
        assert server.wait_ready(120), server.status_text
        page, ui = open_page(browser, server)
        s = server.session

        def settled() -> bool:  # the camera's flight home is over
            before = np.array(ui.client.camera.position)
            time.sleep(0.5)
            return bool(np.allclose(before, ui.client.camera.position))

        wait_for(settled, 20, "the camera to settle")
        doubled = np.flatnonzero(s.prepared.layers.doubled_share > 0.5)
        uv, depth = project_points(s.display_xyz, server.camera_state(ui.client))
        ok = np.isin(s.display_patch, doubled) & (depth > 0) & np.all((uv > 0.1) & (uv < 0.9), axis=1)
        cand = np.flatnonzero(ok)
        eye = np.asarray(ui.client.camera.position, dtype=float)
        # the point nearest the view's centre whose ray the inspector picks a doubled patch on (the
        # floor can lie in front of the wall)
        k = next(int(c) for c in cand[np.argsort(np.linalg.norm(uv[cand] - 0.5, axis=1))]
                 if server.pick(ui.client, eye, (s.display_xyz[c] - eye) / np.linalg.norm(s.display_xyz[c] - eye))
                 in doubled)
        box = page.locator("canvas").first.bounding_box()
        page.mouse.click(box["x"] + uv[k, 0] * box["width"], box["y"] + uv[k, 1] * box["height"])
        wait_for(lambda: len(ui.selection) == 1, 15, "a patch to be selected")
        (p,) = ui.selection
        copy = s.prepared.layers.copy_of(p)
        assert copy.size > 100, (p, s.prepared.layers.doubled_share[p])
        wait_for(lambda: ui.copy_cloud is not None and ui.copy_cloud.visible, 10, "the copy to be drawn")
        assert len(ui.copy_cloud.points) == s.display_positions_of(copy).size
        page.get_by_text("points drawn in magenta").first.wait_for(timeout=10_000)
        SHOTS.mkdir(exist_ok=True)
        page.screenshot(path=str(SHOTS / "copy.png"))
        page.get_by_role("tab", name="View").click()
        page.get_by_text("Show the copy").first.click()
        wait_for(lambda: not ui.copy_cloud.visible, 10, "the copy to be hidden")
        assert len(ui.sel_cloud.points) == s.display_mask_of(np.array([p])).sum()
        # the Scan list (the map has a scan field): the copy's scan first, picking it selects its flags
        page.get_by_role("tab", name="Label").click()
        page.locator("input[value='(pick a scan)']").first.click()
        page.get_by_role("option", name="1. scan 1 (").first.click()
        want = sorted(s.flagged_patches_of_scan(1).tolist())
        wait_for(lambda: sorted(ui.selection) == want and len(want) > 0, 15, "the scan's flagged patches")
        page.close()
    finally:
        server.stop()


def test_every_tab_opens_on_the_whole_map(browser: Any, tmp_path: Path) -> None:
    """The first tab, a second one and a reload each open with the map in view (viser moves the
    camera's target along with its position: a later tab, whose camera starts at viser's default,
    looked 100 m past the sample map)."""
    from app.picking import project_points
    from app.server import run_server

    srv = run_server(Path(__file__).resolve().parents[2] / "sample_maps" / "town_small_seed1.ply", None,
                     port=free_port(), block=False, work_dir=tmp_path / "work")
    try:
        assert srv.wait_ready(180), srv.status_text

        def in_view(ui: Any) -> float:
            def settled() -> bool:
                before = np.array(ui.client.camera.position)
                time.sleep(0.5)
                return bool(np.allclose(before, ui.client.camera.position))

            wait_for(settled, 20, "the camera to settle")
            uv, depth = project_points(srv.session.display_xyz, srv.camera_state(ui.client))
            return float(np.mean((depth > 0) & np.all((uv >= 0) & (uv <= 1), axis=1)))

        a, ua = open_page(browser, srv)
        b, ub = open_page(browser, srv)
        shares = [in_view(ua), in_view(ub)]
        before = set(srv._uis)
        b.reload()
        uc = wait_for(lambda: next((u for k, u in srv._uis.items() if k not in before and u.cloud is not None),
                                   None), 30, "the reloaded tab")
        wait_for(lambda: _camera_ready(uc), 30, "the reloaded tab's camera")
        shares.append(in_view(uc))
        a.close()
        b.close()
        assert min(shares) > 0.9, shares
    finally:
        srv.stop()
