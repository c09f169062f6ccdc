"""Rewrite docs/configuration.md from the configuration models (aerialmap.configdoc)."""

from __future__ import annotations

import sys
from pathlib import Path

from aerialmap.configdoc import write

if __name__ == "__main__":
    print(write(Path(__file__).resolve().parents[1]))
    sys.exit(0)
