"""``python -m sagtwin_ros`` is the ``sagtwin`` command."""

import sys

from sagtwin_ros.cli import main

if __name__ == "__main__":
    sys.exit(main())
