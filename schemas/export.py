"""JSON Schema export of the wire models: ``python -m schemas.export`` rewrites ``schemas/jsonschema/``.

The exported files are committed; ``python -m schemas.export --check`` (and ``tests/test_schemas.py``,
through ``schema_drift``) fails when they drift from the models, so a model change and its schema change
land in the same commit.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from pydantic import BaseModel

from schemas.messages import WIRE_MODELS

#: Where the committed schemas live.
JSONSCHEMA_DIR = Path(__file__).resolve().parent / "jsonschema"


def json_schemas(models: Sequence[type[BaseModel]] = WIRE_MODELS) -> dict[str, str]:
    """File name -> JSON Schema text (sorted keys, 2-space indent, trailing newline) of every wire model."""
    out = {}
    for model in models:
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


def schema_drift(
    schema_dir: Path = JSONSCHEMA_DIR, models: Sequence[type[BaseModel]] = WIRE_MODELS
) -> list[str]:
    """What differs between the schema files in schema_dir and the models, one line each; empty if none."""
    expected = json_schemas(models)
    found = {p.name: p.read_text() for p in sorted(schema_dir.glob("*.json"))}
    problems = [f"{name}: missing" for name in expected if name not in found]
    problems += [f"{name}: no wire model writes it" for name in found if name not in expected]
    problems += [
        f"{name}: drifted from {name.removesuffix('.json')}"
        for name, text in expected.items()
        if name in found and found[name] != text
    ]
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m schemas.export", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=JSONSCHEMA_DIR, help="output folder")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if the files drifted")
    args = parser.parse_args(argv)
    if args.check:
        problems = schema_drift(args.out)
        for line in problems:
            print(line)
        if problems:
            print("run `python -m schemas.export` and commit schemas/jsonschema")
        return 1 if problems else 0
    for path in export_json_schemas(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
