"""Reading a recipe file (TOML): its tables, with ``{vars}`` filled in; shared
by ``recipe`` (the whole training) and ``train --recipe FILE:NAME`` (one run)."""

from __future__ import annotations

from pathlib import Path

from abot_edge.errors import AbotEdgeError

TABLES = {"vars", "start", "train", "blend", "validate", "package"}


def _fill(value, variables: dict):
    """``{name}`` in every string of ``value`` (lists and tables too) -> its variable."""
    if isinstance(value, str):
        try:
            return value.format_map(variables)
        except KeyError as e:
            raise AbotEdgeError(f"recipe: {value!r} names {e}, which is not set (--set {e.args[0]}=...)") from None
    if isinstance(value, list):
        return [_fill(v, variables) for v in value]
    if isinstance(value, dict):
        return {k: _fill(v, variables) for k, v in value.items()}
    return value


def load_recipe(path: str | Path, overrides: dict | None = None, out: str | Path | None = None) -> dict:
    """The recipe at ``path`` with its ``[vars]`` (then ``overrides``, and
    ``out``) filled into its strings; unknown tables are an error."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10: the export extra brings tomli
        import tomli as tomllib
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except OSError as e:
        raise AbotEdgeError(f"recipe {str(p)!r}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise AbotEdgeError(f"recipe {str(p)!r}: not valid TOML ({e})") from None
    bad = sorted(set(raw) - TABLES)
    if bad:
        raise AbotEdgeError(f"recipe {str(p)!r}: unknown tables {bad}; a recipe has {sorted(TABLES)}")
    variables = {**raw.get("vars", {}), **(overrides or {})}
    if out is not None:
        variables["out"] = str(out)
    return _fill({k: v for k, v in raw.items() if k != "vars"}, variables)


def train_table(spec: str) -> dict:
    """``FILE[:NAME]`` -> the options of its ``[train.NAME]`` table (NAME may
    be left out when there is one); ``init`` naming another of the recipe's
    checkpoints needs ``abot-edge recipe``, which knows where they are."""
    path, name = (spec, "") if Path(spec).is_file() or ":" not in spec else spec.rsplit(":", 1)
    tables = load_recipe(path).get("train", {})
    if not name:
        if len(tables) != 1:
            raise AbotEdgeError(f"--recipe {spec!r}: say which table, one of {sorted(tables)} (FILE:NAME)")
        name = next(iter(tables))
    if name not in tables:
        raise AbotEdgeError(f"--recipe {spec!r}: no [train.{name}] table; it has {sorted(tables)}")
    return dict(tables[name])
