"""Print the app's OpenAPI document as YAML: ``make openapi`` writes it to openapi.yaml."""

from __future__ import annotations

import sys

import yaml

from .app import create_app
from .settings import Settings


def render() -> str:
    spec = create_app(Settings()).openapi()
    return yaml.safe_dump(spec, sort_keys=False, allow_unicode=True, width=100)


if __name__ == "__main__":
    sys.stdout.write(render())
