"""``falls``'s command line, by its old name: the app and ``main`` of :mod:`pipeline.commands`
(``python -m pipeline.cli ...`` runs it as ``falls ...`` does)."""

from __future__ import annotations

from pipeline.commands import app, main

__all__ = ["app", "main"]

if __name__ == "__main__":
    main()
