"""The app's part that runs in the browser page: ``web_assets/page/annotator.js``, installed once per page.

viser has no hook for a page script; an HTML element's ``onerror`` attribute runs (viser's HTML
widget sets its content as inner HTML, where ``<script>`` tags do not run), so a hidden image
that fails to load starts it. What the script does is in its header: zoom towards the pointer,
thinning the point clouds on slow frames (a browser without a GPU), crisp range image pixels
and panning in its view, the "/" key for the class search box, the number keys (and Shift
with them) on any keyboard layout, and "Server stopped" when the connection is lost.
``window.__annPage.state`` says what it is doing (the browser tests read it).
"""

from __future__ import annotations

import html
from functools import lru_cache

from web_assets import asset_path


@lru_cache(maxsize=1)
def page_script() -> str:
    return asset_path("page", "annotator.js").read_text()


def page_helper(client) -> None:
    """Install the page script in ``client``'s page (a no-op when a reload finds it there)."""
    js = html.escape(page_script(), quote=True)
    client.gui.add_html(f'<img src="data:," alt="" style="display:none" data-js="{js}" '
                        f'onerror="(0, eval)(this.getAttribute(\'data-js\'))">')
