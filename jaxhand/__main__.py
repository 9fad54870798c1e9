"""``python -m jaxhand``: see :mod:`jaxhand.app.cli`."""
import sys

from jaxhand.app.cli import main

sys.exit(main())
