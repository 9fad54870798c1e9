"""``python -m jaxhand``: see :mod:`jaxhand.cli`."""
import sys

from jaxhand.cli import main

sys.exit(main())
