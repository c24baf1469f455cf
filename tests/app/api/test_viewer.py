"""The web viewer at ``/`` in a real browser (Debian's chromium driven by Playwright), API keys
on, against a real uvicorn on SQLite and Postgres: the key prompt, the map list, the drawn map,
a keyframe, a relocalization with its charts, an export and an API error on the page."""

from __future__ import annotations

import io
import os
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from app.main import create_app
from app.services import access
from app.services.mapbuilder import MapBuilder
from tests.utils.service import Drive, loopback_server, service_settings
from tests.utils.viewer_shot import add_session, browser_unavailable_reason, create_map, viewer

EXPORT_FORMATS = {"bundle", "kitti", "tum", "json", "colmap"}
BACKGROUND = (0xF6, 0xF6, 0xF2)  # the map's ground (viewer.css)
K = 8
# each element's centre on the page and its width
CENTRES = "es => es.map(e => e.getBoundingClientRect()).map(r => [r.x + r.width / 2, r.y + r.height / 2, r.width])"


@pytest.fixture
def browser() -> None:
    """Skip, saying why, where no browser or no Playwright is installed (CI fails instead)."""
    reason = browser_unavailable_reason()
    if reason is not None:
        if os.environ.get("ATDN_REQUIRE_BROWSER") == "1":
            pytest.fail(f"ATDN_REQUIRE_BROWSER is set but {reason}")
        pytest.skip(f"browser test skipped: {reason}")


def _neighbours(graph: dict, keyframe_id: int) -> set[int]:
    """The keyframes that share an edge of the pose graph with this one."""
    ends = [(e["source"], e["target"]) for e in graph["edges"]]
    return {b if a == keyframe_id else a for a, b in ends if keyframe_id in (a, b)}


def test_the_page_and_its_assets_need_no_key(make_client) -> None:
    client: TestClient = make_client(auth=True)
    page = client.get("/")
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert "default-src 'none'" in page.headers["content-security-policy"]
    for asset in ("viewer.js", "viewer.css"):
        assert f"/viewer/{asset}" in page.text
        assert client.get(f"/viewer/{asset}").status_code == 200
    assert client.get("/viewer/..%2Fapi%2Fdeps.py").status_code == 404  # only the three assets
    assert client.get("/viewer/secrets.txt").json()["code"] == "not_found"
    assert client.get("/v1/maps").status_code == 401  # the API behind it still wants a key
    assert "/" not in client.get("/openapi.json").json()["paths"]


def test_viewer_in_a_real_browser(
    browser: None, migrated_url: str, data_dir: Path, pipeline, drive: Drive, tmp_path: Path
) -> None:
    app = create_app(service_settings(data_dir, migrated_url, auth=True), pipeline=pipeline)
    with loopback_server(app) as url:
        services = app.state.services
        key = access.create_key(services.sessions, role="admin", name="viewer").key
        with httpx.Client(base_url=url, timeout=60, headers={"Authorization": f"Bearer {key}"}) as http:
            map_id = create_map(http, name="viewer street")
            add_session(http, map_id, drive, vehicle="car-a", first=0, stop=20)
            second = add_session(http, map_id, drive, vehicle="car-b", first=12, stop=32)
            MapBuilder(services).run_until_idle()
            summary = http.get(f"/v1/maps/{map_id}").json()
            graph = http.get(f"/v1/maps/{map_id}/graph").json()
            ours = [n for n in graph["nodes"] if n["session_id"] == second]
            clicked = ours[len(ours) // 2]
            stored = {12 + n["frame_index"] for n in ours}
            query = drive.pngs[next(i for i in range(14, 30) if i not in stored)]  # not a keyframe's image
            truth = http.post(
                f"/v1/maps/{map_id}/relocalize", files={"image": ("q.png", query, "image/png")}, data={"k": str(K)}
            ).json()
            not_an_image = {"image": ("notes.png", b"no image", "image/png")}
            refused = http.post(f"/v1/maps/{map_id}/relocalize", files=not_an_image)
            exported = http.get(f"/v1/maps/{map_id}/export", params={"format": "kitti"}).text
            image_size = Image.open(io.BytesIO(http.get(f"/v1/keyframes/{clicked['id']}/image").content)).size
        graph_edges = [e for e in graph["edges"] if e["kind"] != "odometry"]
        assert any(e["kind"] == "inter_session" and e["status"] == "accepted" for e in graph_edges), graph_edges
        assert refused.status_code == 422

        with viewer(url) as view:
            page = view.page
            # 1. the page asks for a key, and again when the API refuses the one it was given
            assert "needs an API key" in view.enter_key("atdn_00000000_" + "A" * 43)
            assert "not valid" in view.enter_key(key)
            page.wait_for_selector(f"#maps tr[data-map-id='{map_id}']")
            row = page.locator(f"#maps tr[data-map-id='{map_id}'] td").all_inner_texts()
            counts = ("session_count", "frame_count", "keyframe_count", "loop_edges")
            assert row == ["viewer street", *(str(summary[c]) for c in counts)]

            # 2. the map: every session's trajectory, every keyframe, every loop and inter-session edge
            view.open_map(map_id)
            drawn = page.eval_on_selector_all("#keyframes circle", "cs => cs.map(c => Number(c.dataset.keyframeId))")
            assert sorted(drawn) == sorted(n["id"] for n in graph["nodes"])
            lines = page.eval_on_selector_all("#trajectories polyline", "ps => ps.map(p => p.points.numberOfItems)")
            assert lines == [20, 20]
            assert page.locator("#edges path").count() == len(graph_edges)
            assert page.locator("#legend").inner_text().count("car-") == 2
            box = page.locator("#map").bounding_box()
            assert box is not None
            shot = Image.open(io.BytesIO(page.locator("#map").screenshot())).convert("RGB")
            for x, y, width in page.eval_on_selector_all("#keyframes circle", CENTRES):
                assert width > 3, "keyframes are drawn with a size on screen"
                assert box["x"] < x < box["x"] + box["width"] and box["y"] < y < box["y"] + box["height"]
                assert shot.getpixel((int(x - box["x"]), int(y - box["y"]))) != BACKGROUND

            # pan (drag on the ground) and zoom (wheel about the cursor) move the keyframes on screen
            start = np.array(page.eval_on_selector_all("#keyframes circle", CENTRES))[:, :2]
            page.mouse.move(box["x"] + 30, box["y"] + 30)
            page.mouse.down()
            page.mouse.move(box["x"] + 90, box["y"] + 70, steps=5)
            page.mouse.up()
            panned = np.array(page.eval_on_selector_all("#keyframes circle", CENTRES))[:, :2]
            np.testing.assert_allclose(panned - start, np.broadcast_to([60, 40], start.shape), atol=0.5)
            page.mouse.wheel(0, -300)
            zoomed = np.array(page.eval_on_selector_all("#keyframes circle", CENTRES))[:, :2]
            assert np.ptp(zoomed, axis=0).max() > 1.2 * np.ptp(panned, axis=0).max()
            page.click("#fit")
            np.testing.assert_allclose(
                np.array(page.eval_on_selector_all("#keyframes circle", CENTRES))[:, :2], start, atol=0.5
            )

            # 3. a keyframe: its image, pose, session and neighbours
            view.click_keyframe(clicked["id"])
            assert page.eval_on_selector("#kf-image", "i => [i.naturalWidth, i.naturalHeight]") == list(image_size)
            assert page.locator("#kf-pose td").all_inner_texts() == [f"{v:.4f}" for v in clicked["pose"]]
            facts = page.inner_text("#kf-facts")
            assert f"session {second} · car-b" in facts and str(clicked["frame_index"]) in facts
            listed = page.eval_on_selector_all("#kf-neighbours button", "bs => bs.map(b => +b.dataset.keyframeId)")
            assert set(listed) == _neighbours(graph, clicked["id"]) and len(listed) >= 2

            # 4. relocalize a dropped frame: the same answer as the API, drawn, and charted
            view.relocalize(query, name="query.png", mime="image/png", k=K, drop=True)
            assert view.error() is None
            assert f"keyframe {truth['keyframe_id']}" in page.inner_text("#reloc-result")
            assert page.locator("#reloc .query").count() == 1
            assert page.locator("#reloc circle.candidate").count() == K
            assert page.locator("#chart-index circle.point").count() == K
            best = page.eval_on_selector("#chart-index circle.point.best", "p => Number(p.dataset.keyframeId)")
            assert best == truth["keyframe_id"]
            bars = page.eval_on_selector_all("#chart-hist rect.bar", "bs => bs.map(b => Number(b.dataset.count))")
            assert sum(bars) == K
            assert f"top-k only: the {K} nearest of {len(graph['nodes'])}" in (page.text_content("#chart-index") or "")
            page.screenshot(path=str(tmp_path / "viewer.png"))

            # 5. an export downloads with the key; an API error is shown with its detail
            formats = page.eval_on_selector_all("#exports button", "bs => bs.map(b => b.dataset.format)")
            assert set(formats) == EXPORT_FORMATS
            download = view.export("kitti")
            assert download.suggested_filename == f"map_{map_id}_keyframes.txt"
            assert Path(download.path()).read_text() == exported
            view.relocalize(b"no image", name="notes.png", mime="image/png", k=K, drop=False)
            assert view.error() == f"422 {refused.json()['detail']}"

            assert view.page_errors == []
            strangers = [u for u in view.requests if not u.startswith((f"{url}/", "blob:", "data:"))]
            assert strangers == [], "the page loads nothing from elsewhere"
    assert (tmp_path / "viewer.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
