"""``python -m pbomac ...``: the same as the ``pbomac`` command."""

from pbomac.cli import main

raise SystemExit(main())
