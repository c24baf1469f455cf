"""The web viewer in a real browser: the steps tests/app/api/test_viewer.py takes, and the
README's screenshot made by the same steps (``make screenshot``)::

    python -m tests.utils.viewer_shot docs/viewer.png

The browser is Debian's chromium (``apt-get install -y chromium chromium-driver``), driven by
Playwright from PyPI; Playwright's own browser downloads are never used.
"""

from __future__ import annotations

import argparse
import base64
import json
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx

from tests.utils.service import Drive, frames_form, street_twice

if TYPE_CHECKING:
    from playwright.sync_api import Download, Page

BROWSER = Path("/usr/bin/chromium")
BROWSER_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
VIEWPORT = {"width": 1600, "height": 900}
TIMEOUT_MS = 30_000


def browser_unavailable_reason() -> str | None:
    """Why the viewer cannot be driven here, or None."""
    if not BROWSER.exists():
        return f"no browser at {BROWSER} (apt-get install -y chromium chromium-driver)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[dev]')"
    return None


def create_map(http: httpx.Client, *, name: str) -> int:
    r = http.post("/v1/maps", json={"name": name, "description": "a rendered street"})
    r.raise_for_status()
    return int(r.json()["id"])


def add_session(http: httpx.Client, map_id: int, drive: Drive, *, vehicle: str, first: int, stop: int) -> int:
    """A session of frames ``first..stop-1`` of ``drive`` (counted from 0), uploaded through HTTP."""
    r = http.post(f"/v1/maps/{map_id}/sessions", json={"vehicle_id": vehicle, "camera": drive.camera})
    r.raise_for_status()
    session_id = int(r.json()["id"])
    for start in range(first, stop, 32):
        files, data = frames_form(drive, start, min(stop, start + 32))
        meta = json.loads(data["meta"])
        for frame in meta["frames"]:
            frame["index"] -= first
        r = http.post(f"/v1/sessions/{session_id}/frames", files=files, data={"meta": json.dumps(meta)})
        r.raise_for_status()
    return session_id


@dataclass
class Viewer:
    """One page of the viewer, with what it asked for and what broke in it."""

    page: Page
    base_url: str
    requests: list[str] = field(default_factory=list)
    page_errors: list[str] = field(default_factory=list)

    def enter_key(self, key: str) -> str:
        """Answer the key prompt; returns what the prompt said."""
        self.page.wait_for_selector("#key-dialog[open]")
        said = self.page.inner_text("#key-error")
        self.page.fill("#key-input", key)
        self.page.click("#key-submit")
        return said

    def open_map(self, map_id: int) -> None:
        """Choose the map in the list; returns once its keyframes are drawn."""
        self.page.click(f"#maps tr[data-map-id='{map_id}']")
        self.page.wait_for_selector(f"#maps tr.current[data-map-id='{map_id}']")
        self.page.wait_for_selector("#keyframes circle.keyframe")

    def click_keyframe(self, keyframe_id: int) -> None:
        """Click the keyframe on the map; returns once its image has loaded."""
        self.page.click(f"#keyframes circle[data-keyframe-id='{keyframe_id}']")
        self.page.wait_for_function(
            "id => document.querySelector('#kf-id').textContent === String(id)"
            " && document.querySelector('#kf-image').naturalWidth > 0",
            arg=keyframe_id,
        )

    def relocalize(self, image: bytes, *, name: str, mime: str, k: int, drop: bool) -> None:
        """Relocalize ``image`` by dropping it on the map (``drop``) or through the file input;
        returns once the answer or an error shows."""
        self.page.fill("#reloc-k", str(k))
        self.page.evaluate("() => { document.querySelector('#reloc-answer').replaceChildren() }")
        if drop:
            self.page.evaluate(
                """([data, name, mime]) => {
                    const bytes = Uint8Array.from(atob(data), (c) => c.charCodeAt(0));
                    const transfer = new DataTransfer();
                    transfer.items.add(new File([bytes], name, { type: mime }));
                    const view = document.querySelector('#view');
                    for (const type of ['dragenter', 'dragover', 'drop']) {
                        const init = { dataTransfer: transfer, bubbles: true, cancelable: true };
                        view.dispatchEvent(new DragEvent(type, init));
                    }
                }""",
                [base64.b64encode(image).decode(), name, mime],
            )
        else:
            self.page.set_input_files("#reloc-file", files={"name": name, "mimeType": mime, "buffer": image})
        self.page.wait_for_selector("#reloc-result, #error:not([hidden])")

    def export(self, fmt: str) -> Download:
        with self.page.expect_download() as download:
            self.page.click(f"#exports button[data-format='{fmt}']")
        return download.value

    def error(self) -> str | None:
        """The error the page shows, or None."""
        return None if self.page.is_hidden("#error") else self.page.inner_text("#error-text")


@contextmanager
def viewer(base_url: str) -> Iterator[Viewer]:
    """The viewer at ``base_url``/ in a headless chromium."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(BROWSER), args=BROWSER_ARGS)
        try:
            context = browser.new_context(viewport=VIEWPORT, accept_downloads=True)  # type: ignore[arg-type]
            context.set_default_timeout(TIMEOUT_MS)
            page = context.new_page()
            view = Viewer(page, base_url)
            page.on("request", lambda request: view.requests.append(request.url))
            page.on("pageerror", lambda error: view.page_errors.append(str(error)))
            page.goto(f"{base_url}/")
            yield view
        finally:
            browser.close()


def walk(view: Viewer, *, key: str, map_id: int, keyframe_id: int, query: bytes, k: int) -> None:
    """The page's main path: the key, the map, a keyframe, a relocalization."""
    view.enter_key(key)
    view.open_map(map_id)
    view.click_keyframe(keyframe_id)
    view.relocalize(query, name="query.png", mime="image/png", k=k, drop=True)
    if view.error() is not None:
        raise RuntimeError(f"the viewer shows an error: {view.error()}")


# --------------------------------------------------------------------------- make screenshot


def _street(root: Path) -> tuple[Drive, Drive]:
    """One procedural street with a corner (seed 46 turns 80 degrees), rendered twice with other
    exposure and noise: two vehicles' drives."""
    return street_twice(root, frames=110, seed=46)


def main(argv: Sequence[str] | None = None) -> Path:
    """Render a small two-vehicle map, serve it with API keys on, walk the viewer, save the page."""
    from app.main import create_app
    from app.services import access
    from app.services.mapbuilder import MapBuilder
    from tests.utils.service import loopback_server, service_settings

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, nargs="?", default=Path("docs/viewer.png"))
    args = parser.parse_args(argv)
    reason = browser_unavailable_reason()
    if reason is not None:
        raise SystemExit(f"cannot take the screenshot: {reason}")
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="atdn-shot-") as tmp:
        root = Path(tmp)
        a, b = _street(root / "street")
        settings = service_settings(root / "data", f"sqlite:///{root / 'atdn.sqlite3'}", auth=True)
        app = create_app(settings)
        with loopback_server(app) as url:
            services: Any = app.state.services
            key = access.create_key(services.sessions, role="admin", name="screenshot").key
            with httpx.Client(base_url=url, timeout=120, headers={"Authorization": f"Bearer {key}"}) as http:
                map_id = create_map(http, name="rendered street")
                add_session(http, map_id, a, vehicle="car-a", first=0, stop=70)
                second = add_session(http, map_id, b, vehicle="car-b", first=35, stop=110)
                MapBuilder(services).run_until_idle()
                graph = http.get(f"/v1/maps/{map_id}/graph").json()
            # one of car-b's keyframes (drawn last, they lie on top where the drives overlap), and a
            # query from car-b's drive that is not a keyframe, in the stretch both vehicles drove
            ours = [n for n in graph["nodes"] if n["session_id"] == second]
            keyframe_id = ours[len(ours) // 2]["id"]
            stored = {35 + n["frame_index"] for n in ours}
            query = next(i for i in range(55, 70) if i not in stored)
            with viewer(url) as view:
                walk(view, key=key, map_id=map_id, keyframe_id=keyframe_id, query=b.pngs[query], k=20)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                view.page.screenshot(path=str(args.out))
    print(f"wrote {args.out} in {time.monotonic() - started:.0f} s")
    return args.out


if __name__ == "__main__":
    main()
