"""A user's own cost term: a Python callable the spec names by import path, and the digest that says which code it is.

`{method: custom, name: plausibility, term: "examples.plausibility_terms:plausibility", lambda: 0.05}` trains on
r_t - lambda * term(actions, previous_actions, observations) per step (docs/spec.md, "Your own method"):

    term(actions: (N, A) float64, previous_actions: (N, A) float64, observations: (N, O) float64) -> (N,) costs

`actions` are the commanded (clipped) actions of the N training envs at step t, `previous_actions` those of step
t-1 (at an episode's first step, the action itself), `observations` what the policy saw when it chose them. The
arrays are read-only; the result must be N finite numbers. A reward term is a cost with its sign flipped.

The code is part of every cell id of the method: `term_identity(path)` is `{"path", "sha256"}`, the digest of the
bytes of the module file the path names (what runs, whether the module came from an installed package, an
editable checkout or a file a Ray job shipped), or, for a module with no Python source, `{"path", "distribution",
"version"}` of the installed distribution it belongs to. A worker loads it with `load_term(identity)`, which refuses
when the code it finds is not the code the id names. Only that one file is hashed: helpers it imports from other
modules are not, so keep the term and what it depends on in one file (or in a versioned, compiled distribution).

Modules are imported the way `python` run from the current directory would (installed packages and PYTHONPATH
first, then the current directory), as Ray puts the driver's current directory on its workers' path.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import importlib.metadata
import inspect
import os
import re
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

from pgsim.errors import SpecError

TERM_CALL = "term(actions, previous_actions, observations) -> (N,) costs"

_PATH = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")

# The sha256 of each term module's file as it was when this process imported it: a long-lived process (a Ray
# worker, a notebook) re-imports a module whose file has changed since, so the code it runs is the code it hashed.
_IMPORTED_DIGESTS: dict[str, str] = {}


class TermError(SpecError):
    """A custom term that cannot be used, as one line naming the path and what to do."""


def check_path_syntax(path: str) -> str:
    if not _PATH.match(path):
        raise TermError(f"expected 'module:callable' (e.g. 'examples.plausibility_terms:plausibility'), got {path!r}")
    return path


def term_identity(path: str) -> dict[str, str]:
    """What a cell id holds of the term at `path`: its path and the digest of its code. Raises TermError (one line)
    when the path does not import, does not name a callable, or names one that cannot be called as a term."""
    module = _import(check_path_syntax(path).split(":")[0])
    resolve_callable(path, module)
    return {"path": path, **_code_identity(module)}


def load_term(identity: dict[str, Any]) -> Callable[..., Any]:
    """The callable a cell's identity names, or TermError when this process finds other code at its path."""
    path = identity["path"]
    module = _import(path.split(":")[0])
    here, named = _code_identity(module), {key: value for key, value in identity.items() if key != "path"}
    if here != named:
        raise TermError(f"term {path!r}: the code here ({_describe(here)} in {_where(module)}) is not the code the "
                        f"cell id names ({_describe(named)}); give every worker the same file (docs/spec.md, "
                        "\"Your own method\"), or validate and run the spec again where the new code is")
    return resolve_callable(path, module)


def resolve_callable(path: str, module: ModuleType) -> Callable[..., Any]:
    target: Any = module
    module_name, attributes = path.split(":")
    for depth, attribute in enumerate(attributes.split(".")):
        if not hasattr(target, attribute):
            owner = module_name if depth == 0 else ".".join([module_name, *attributes.split(".")[:depth]])
            raise TermError(f"{path!r}: module {owner!r} has no attribute {attribute!r}")
        target = getattr(target, attribute)
    if not callable(target):
        raise TermError(f"{path!r} is a {type(target).__name__}, not a callable; a term is called as {TERM_CALL}")
    term: Callable[..., Any] = target
    try:
        signature = inspect.signature(term)
    except (TypeError, ValueError):
        return term  # a builtin without a signature: the worker checks what it returns
    try:
        signature.bind(None, None, None)
    except TypeError as exc:
        raise TermError(f"{path!r} has the signature {signature} ({exc}); a term is called as {TERM_CALL}") from None
    return term


def _import(module_name: str) -> ModuleType:
    with _current_directory_on_path():
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:  # noqa: BLE001 - any error the user's module raises on import, as one line
            raise TermError(f"cannot import module {module_name!r} ({_first_line(exc)}); install it in this "
                            "environment, or run from the folder that holds it or put that folder on PYTHONPATH"
                            ) from None
        source = _source_file(module)
        if source is None:
            return module
        digest = _file_digest(source)
        if _IMPORTED_DIGESTS.setdefault(module_name, digest) != digest:
            _drop_bytecode(module)
            try:
                module = importlib.reload(module)
            except Exception as exc:  # noqa: BLE001
                raise TermError(f"cannot re-import module {module_name!r} after {source} changed "
                                f"({_first_line(exc)})") from None
            _IMPORTED_DIGESTS[module_name] = digest
    return module


def _drop_bytecode(module: ModuleType) -> None:
    """Forget the module's cached bytecode: it records the source's mtime in whole seconds and its size, so a file
    rewritten within a second at the same size would otherwise reload its old code."""
    importlib.invalidate_caches()
    cached = getattr(module, "__cached__", None)
    if cached:
        with contextlib.suppress(OSError):
            os.unlink(cached)


@contextlib.contextmanager
def _current_directory_on_path() -> Iterator[None]:
    """The current directory at the end of sys.path while a term module imports (`python -c` puts it first; last
    here, so an installed package of the same name wins)."""
    here = os.getcwd()
    added = here not in sys.path and "" not in sys.path
    if added:
        sys.path.append(here)
    try:
        yield
    finally:
        if added and here in sys.path:
            sys.path.remove(here)


def _code_identity(module: ModuleType) -> dict[str, str]:
    source = _source_file(module)
    if source is not None:
        return {"sha256": _file_digest(source)}
    top = module.__name__.split(".")[0]
    distributions = importlib.metadata.packages_distributions().get(top, [])
    if len(distributions) != 1:
        raise TermError(f"module {module.__name__!r} has no Python source file and "
                        f"{'belongs to no' if not distributions else 'to several'} installed distributions, so "
                        "nothing says which code it is; give the term a .py module")
    name = distributions[0]
    return {"distribution": name, "version": importlib.metadata.version(name)}


def _source_file(module: ModuleType) -> Path | None:
    file = getattr(module, "__file__", None)
    return Path(file) if file and file.endswith(".py") and Path(file).is_file() else None


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _describe(code: dict[str, str]) -> str:
    if "sha256" in code:
        return f"sha256 {code['sha256'][:12]}..."
    return f"{code.get('distribution')} {code.get('version')}"


def _where(module: ModuleType) -> str:
    return str(_source_file(module) or module.__name__)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__
