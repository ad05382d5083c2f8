"""JSON Schema export of the wire models: ``python -m schemas.export`` rewrites ``schemas/jsonschema/``.

The exported files are committed; ``tests/test_schemas.py`` fails when they drift from the models, so a
model change and its schema change land in the same commit.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from schemas.messages import WIRE_MODELS

#: Where the committed schemas live.
JSONSCHEMA_DIR = Path(__file__).resolve().parent / "jsonschema"


def json_schemas() -> dict[str, str]:
    """File name -> JSON Schema text (sorted keys, 2-space indent, trailing newline) of every wire model."""
    out = {}
    for model in WIRE_MODELS:
        schema = model.model_json_schema(mode="validation")
        schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
        schema["$id"] = f"https://fsd-service/schemas/{model.__name__}.json"
        out[f"{model.__name__}.json"] = json.dumps(schema, indent=2, sort_keys=True) + "\n"
    return out


def export_json_schemas(out_dir: Path = JSONSCHEMA_DIR) -> list[Path]:
    """Write every wire model's JSON Schema into out_dir; returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in json_schemas().items():
        path = out_dir / name
        path.write_text(text)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m schemas.export", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=JSONSCHEMA_DIR, help="output folder")
    args = parser.parse_args(argv)
    for path in export_json_schemas(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
