"""The browser annotation app (viser): ``AnnotationApp(path).start(port=0)``.

- ``AnnotationApp``: the server of one scan, folder or dataset; one ``ClientUI`` per tab;
- ``register_serve``: its ``annotator serve`` sub-command (``annotator.cli`` adds it);
- ``colors``: the point and range-image colours of each colour mode;
- ``browser``: drives the app in a real headless chromium (Playwright), for tests and benches;
- ``Suggested``: a frame's suggestions as the tabs show them, and ``CLASS_BUTTONS``, how many of
  its classes (the most suggested) get a button under "Accept one class";
- ``ClassKeys``: which class each number key picks (Shift with it accepts as that class).
"""

from . import _browser as browser
from . import _colors as colors
from ._serve import register as register_serve
from ._choices import CLASS_BUTTONS as CLASS_BUTTONS
from ._keys import ClassKeys as ClassKeys
from ._server import AnnotationApp as AnnotationApp
from ._suggested import Suggested as Suggested

__all__ = ["CLASS_BUTTONS", "AnnotationApp", "ClassKeys", "Suggested", "browser", "colors", "register_serve"]
