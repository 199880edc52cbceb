"""python -m model.train: the training CLI (model.train.loop)."""
from .loop import main

raise SystemExit(main())
