"""The interactive cage editor in the browser (viser): `cagejax.view(model, cage, method)` starts it and
returns a `Viewer` handle (the deformed cage and model as arrays, edits, saving, `close()`)."""

from ._edit import CageEdits as CageEdits
from ._edit import ViewerError as ViewerError
from ._scene import COLOR_MODES as COLOR_MODES
from ._viewer import Viewer as Viewer
from ._viewer import view as view
