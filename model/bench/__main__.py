"""python -m model.bench: the benchmark CLI (model.bench.bench)."""
from .bench import main

raise SystemExit(main())
