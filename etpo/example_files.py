"""``etpo examples``: list the plant files and records shipped with etpo, or copy them into a folder.

A pip user has no checkout, so this is how the examples the docs name (``academic.toml``, the
``cascaded_tanks`` record, ...) reach the working directory. A record is copied as a folder with
its README, which holds the data's source and licence. Nothing is ever overwritten: if any target
exists, nothing is copied and one line names it.
"""

from __future__ import annotations

import argparse
import shutil
from dataclasses import dataclass
from pathlib import Path

from etpo.resources import example_plant, example_plants, example_record, example_records
from etpo.shared.errors import InputError

__all__ = ["DESCRIPTION", "Example", "add_arguments", "copy_examples", "run", "shipped_examples"]

DESCRIPTION = "List the plant files and data records shipped with etpo, or copy them into a directory (-o DIR)."


@dataclass(frozen=True)
class Example:
    """One shipped example: a plant file or a record folder."""

    name: str
    kind: str  # "plant file" or "record"
    path: Path
    summary: str


def _summary(path: Path) -> str:
    """The first sentence of the comment or heading ``path`` opens with (marks and line breaks removed)."""
    lines = []
    for line in path.read_text().splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    text = " ".join(ln for ln in lines if ln)
    end = text.find(". ")
    return text if end < 0 else text[: end + 1]


def shipped_examples() -> list[Example]:
    """Every shipped example, plant files first, each with the first line of its text as a summary."""
    out = [Example(n, "plant file", p, _summary(p)) for n in example_plants() for p in [example_plant(n)]]
    for name in example_records():
        folder = example_record(name)
        out.append(Example(f"{name}/", "record", folder, _summary(folder / "README.md")))
    return out


def _select(names: list[str]) -> list[Example]:
    """The examples ``names`` ask for (all if empty); a plant may be named without ``.toml``, a record without ``/``."""
    shipped = shipped_examples()
    if not names:
        return shipped
    by_name = {}
    for ex in shipped:
        by_name[ex.name] = by_name[ex.name.rstrip("/")] = by_name[ex.name.removesuffix(".toml")] = ex
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise InputError(f"no shipped example {unknown[0]!r}; there are: {', '.join(e.name for e in shipped)}")
    return list(dict.fromkeys(by_name[n] for n in names))


def copy_examples(examples: list[Example], out_dir: Path) -> list[Path]:
    """Copy ``examples`` into ``out_dir`` (created if needed); returns what was written.

    Raises
    ------
    InputError
        If a target already exists (nothing is copied then) or ``out_dir`` cannot be written.
    """
    targets = [out_dir / ex.path.name for ex in examples]
    if taken := [t for t in targets if t.exists() or t.is_symlink()]:
        raise InputError(f"{taken[0]} exists; not overwriting it (remove it or choose another -o DIR)")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        for ex, target in zip(examples, targets, strict=True):
            if ex.path.is_dir():
                shutil.copytree(ex.path, target, ignore=shutil.ignore_patterns("__pycache__"))
            else:
                shutil.copyfile(ex.path, target)
    except OSError as exc:
        raise InputError(f"cannot copy the examples into {str(out_dir)!r}: {exc.strerror or exc}") from None
    return targets


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("names", nargs="*", metavar="NAME", help="examples to list or copy (default: all)")
    p.add_argument("-o", "--out", metavar="DIR", help="copy them into DIR (never overwrites) instead of listing them")
    p.epilog = "Example: etpo examples academic -o . && etpo design academic.toml --alpha 0.3 --beta 1.5"


def run(args: argparse.Namespace) -> int:
    chosen = _select(list(args.names))
    if args.out is None:
        width = max(len(ex.name) for ex in chosen)
        for ex in chosen:
            print(f"{ex.name:<{width}}  {ex.kind:<10}  {ex.summary}")
        print("copy them with: etpo examples [NAME ...] -o DIR")
        return 0
    for path in copy_examples(chosen, Path(args.out)):
        print(f"{path}{'/' if path.is_dir() else ''}")
    return 0
