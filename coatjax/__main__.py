"""``python -m coatjax``: the command line (see ``coatjax.cli``)."""
from coatjax.cli import main

raise SystemExit(main())
