"""The browser annotation app (viser): ``AnnotationApp(path).start(port=0)``.

- ``AnnotationApp``: the server of one scan, folder or dataset; one ``ClientUI`` per tab;
- ``register_serve``: its ``annotator serve`` sub-command (``annotator.cli`` adds it);
- ``colors``: the point and range-image colours of each colour mode;
- ``browser``: drives the app in a real headless chromium (Playwright), for tests and benches.
"""

from . import _browser as browser
from . import _colors as colors
from ._serve import register as register_serve
from ._server import AnnotationApp as AnnotationApp

__all__ = ["AnnotationApp", "browser", "colors", "register_serve"]
