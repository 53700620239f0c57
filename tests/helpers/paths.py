"""Where the tests find the repository and the files they read or run (the tests live two or three levels down)."""

from __future__ import annotations

from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[2]
HELPERS = Path(__file__).resolve().parent  # the spawned pool workers and Ray actors import the toy envs from here
