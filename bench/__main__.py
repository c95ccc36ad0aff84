"""``python -m bench``: the side-by-side benchmark."""

from .run import main

raise SystemExit(main())
