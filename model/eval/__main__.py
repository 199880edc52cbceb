"""python -m model.eval: the evaluation CLI (model.eval.evaluate)."""
from .evaluate import main

raise SystemExit(main())
