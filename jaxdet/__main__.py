"""``python -m jaxdet {train,eval,detect}`` (see jaxdet.cli)."""
import sys

from jaxdet.cli import main

sys.exit(main())
