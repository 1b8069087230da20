"""What a pluggable stage (a proposer, a descriptor, a scorer) says about itself: its `StageSpec`.

A stage is one module of its package (`proposals/`, `descriptors/`, `scoring/`) that defines `SPEC` (or `SPECS`,
a tuple, for a family of models built by one function). The package's registry finds those modules (`discover`),
so adding a stage is adding its module (and its test): the registry, the CLI's choices and options, the weights
table (`weights.CHECKPOINTS`), the settings that `cnos infer-bop --resume` compares and the Segmenter's depth
checks all read the spec.

Discovery reads each module's source first (`ast`) and imports only those that assign SPEC or SPECS at their
top level, so shared helper modules of the package are never imported by it. Because the CLI lists the stages
to build its parser, a stage module imports only light modules at its top (the standard library, numpy,
`config`, `errors`, `stages`, light helpers); torch, the model libraries and `masks` load inside its
functions, on the first build.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import CnosError


@dataclass(frozen=True)
class Checkpoint:
    """A downloadable checkpoint and the sha256 of the published file; `pickled`: loading it unpickles code
    (loaded only when its sha256 is this one, or the user trusts the file: `weights.check_pinned_pickle`)."""

    filename: str
    url: str
    sha256: str
    pickled: bool = False


@dataclass(frozen=True)
class Option:
    """A command-line option that sets the field `field` of the stage's config; its default is the field's.

    `flag` is the option ("--sam-model"); a boolean field becomes a switch (store_true) and a field whose
    values are `choices` is restricted to them. Stages may share an option (same flag, same field name)."""

    flag: str
    field: str
    help: str = ""
    choices: tuple[str, ...] | None = None

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


@dataclass(frozen=True)
class StageSpec:
    """One stage: its registry `name`, `build(weights=None, device="cpu", config=None, **options)`, its config
    dataclass (None: it takes none, or one that the CLI cannot describe, as `gt`'s dataset), whether it cannot
    work without depth and K (`needs_depth`) or uses them when given (`uses_depth`), the checkpoints it may
    download (name -> Checkpoint, the names `weights.resolve_checkpoint` takes) and its CLI options."""

    name: str
    build: Callable[..., Any]
    config: type | None = None
    needs_depth: bool = False
    uses_depth: bool = False
    checkpoints: dict[str, Checkpoint] = field(default_factory=dict)
    options: tuple[Option, ...] = ()
    cli: bool = True  # offered by `cnos segment` (False: needs more than an image, as `gt`)

    def config_from(self, values: Any) -> Any:
        """The config its options describe in `values` (an argparse Namespace), the other fields at their
        defaults; None for a stage without a config dataclass."""
        if self.config is None:
            return None
        return self.config(**{option.field: getattr(values, option.dest) for option in self.options})

    def option_default(self, option: Option) -> Any:
        """The default of the config field that `option` sets."""
        if self.config is None:
            raise CnosError(f"{option.flag}: the {self.name} stage has options but no config")
        return {item.name: item.default for item in dataclasses.fields(self.config)}[option.field]


def defines_spec(source: str) -> bool:
    """Whether module source assigns SPEC or SPECS at its top level."""
    for node in ast.parse(source).body:
        targets = node.targets if isinstance(node, ast.Assign) else []
        if isinstance(node, ast.AnnAssign):
            targets = [node.target]
        if any(isinstance(target, ast.Name) and target.id in ("SPEC", "SPECS") for target in targets):
            return True
    return False


def discover(package: str, path: Iterable[str]) -> dict[str, StageSpec]:
    """name -> StageSpec of every module of `package` (the folders of its `__path__`) that defines SPEC or SPECS,
    in module name order; two stages of one name are an error."""
    specs: dict[str, StageSpec] = {}
    files = sorted((file for folder in path for file in Path(folder).glob("*.py")), key=lambda file: file.stem)
    for file in files:
        if file.stem.startswith("_") or not defines_spec(file.read_text()):
            continue
        module = importlib.import_module(f"{package}.{file.stem}")
        found = getattr(module, "SPECS", ()) or ((module.SPEC,) if hasattr(module, "SPEC") else ())
        for spec in found:
            if spec.name in specs:
                raise CnosError(f"{package}: two stages are named {spec.name!r}")
            specs[spec.name] = spec
    return specs


def add_options(parser, specs: Iterable[StageSpec]) -> None:
    """Add every spec's CLI options to an argparse parser, each flag once (shared flags must agree)."""
    seen: dict[str, Option] = {}
    for spec in specs:
        for option in spec.options:
            if option.flag in seen:
                if seen[option.flag].field != option.field:
                    raise CnosError(f"{option.flag}: two stages give it to different fields")
                continue
            seen[option.flag] = option
            default = spec.option_default(option)
            if isinstance(default, bool):
                parser.add_argument(option.flag, action="store_true", help=option.help)
            else:
                kind = type(default) if isinstance(default, (int, float)) else None
                parser.add_argument(option.flag, type=kind, choices=option.choices, default=default,
                                    help=option.help)


def describe_config(config: Any) -> Any:
    """JSON values of a config: a dataclass as its fields (recursively), paths as strings, tuples as lists."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return {item.name: describe_config(getattr(config, item.name)) for item in dataclasses.fields(config)}
    if isinstance(config, (tuple, list)):
        return [describe_config(item) for item in config]
    if isinstance(config, Path):
        return str(config.resolve())
    if config is None or isinstance(config, (bool, int, float, str)):
        return config
    return repr(config)
