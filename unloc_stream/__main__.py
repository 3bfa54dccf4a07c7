"""`python -m unloc_stream` runs the `unloc` command line."""

import sys

from unloc_stream.cli.main import main

sys.exit(main())
