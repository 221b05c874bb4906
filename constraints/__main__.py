"""`python -m constraints MODEL.onnx ...` runs the tp-lint CLI."""

from constraints.cli import main

raise SystemExit(main())
