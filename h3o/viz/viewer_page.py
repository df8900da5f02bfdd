"""The viewer page: one self-contained HTML file per sample (``viewer_html``, ``write_viewer``).

The file holds everything it needs (three.js, the page's script and style, the scene as JSON with the
voxels in base64), so it opens offline in any browser with WebGL, with no server. The pinned three.js
bundle and its licence are in ``h3o/viz/viewer_static/`` (rebuilt by ``static/build-three.sh``).
"""

from __future__ import annotations

import html
import json
import re
from functools import lru_cache
from pathlib import Path

from h3o.core.io import atomic_write_text

STATIC = Path(__file__).with_name("viewer_static")
THREE_JS = STATIC / "three.min.js"
"""three.js r187 (npm ``three@0.187.0``) and its OrbitControls, bundled and minified into one file."""


@lru_cache(maxsize=None)
def static_text(name: str) -> str:
    """A file of ``h3o/viz/viewer_static`` as text; names the file when the installed package lacks it."""
    path = STATIC / name
    if not path.is_file():
        raise FileNotFoundError(f"viewer file {path} is missing from the installed package")
    return path.read_text(encoding="utf-8")


def _inline_script(text: str) -> str:
    # a literal "</script" would end the element early; JSON and JS both read "<\/" as "</"
    return text.replace("</", "<\\/")


def viewer_html(payload: dict) -> str:
    """The page for one ``h3o.viz.viewer_scene.scene_payload`` as HTML text."""
    title = f"h3o occupancy viewer: {payload['token']}"
    scene = json.dumps(payload, separators=(",", ":"), allow_nan=False)
    parts = {
        "TITLE": html.escape(title),
        "STYLE": static_text("viewer.css"),
        "THREE": _inline_script(static_text("three.min.js")),
        "APP": _inline_script(static_text("viewer.js")),
        "SCENE": _inline_script(scene),
    }
    # one pass, so no inserted text is searched for placeholders again
    return re.sub(r"\{\{([A-Z]+)\}\}", lambda m: parts[m.group(1)], static_text("page.html"))


def write_viewer(path, payload: dict) -> Path:
    """Write the page of ``payload`` to ``path`` atomically (parent folders created); returns the path."""
    path = Path(path)
    atomic_write_text(path, viewer_html(payload))
    return path
