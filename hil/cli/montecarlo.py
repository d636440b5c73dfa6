"""``hil montecarlo``: robustness studies over plant variants (:mod:`hil.montecarlo`)."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(sub: Any, name: str, help: str) -> argparse.ArgumentParser:
    from hil.montecarlo import add_montecarlo_parser

    return add_montecarlo_parser(sub)
