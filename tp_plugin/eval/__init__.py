"""Evaluation: JSONL box files, ZOD/nuScenes-style metrics with distance bins, and the report."""
