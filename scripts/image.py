"""Build pgsim's container images here with podman, where no container registry is reachable.

    python scripts/image.py build [--cuda] [--base IMAGE] [--tag TAG]   # `make image` builds the CPU image
    python scripts/image.py base                                        # only the Debian base
    python scripts/image.py check                                       # can podman run containers here?

The CPU image (docker/cpu.Dockerfile) starts FROM a plain Debian bookworm slim image. When that cannot be pulled,
`base` makes one: `debootstrap --variant=minbase bookworm` from the Debian archive this machine's own apt sources
name, slimmed as Debian's slim images are (their dpkg excludes and apt settings, no package caches), with the
same deb822 apt sources, then `podman import`. It is tagged by a digest of that recipe and the mirror, so a
second build reuses it (`--rebuild-base` makes it again: the archive moves on between point releases).

pip inside the build reaches the same package indexes as the host's pip: every index and find-links folder of
`pip config list` is mounted read-only into the build at its own path and passed as PIP_OPTIONS (a build
argument, so nothing of it stays in the image), with this environment's `pip freeze` as constraints, so the image
has the host venv's transitive versions too. Podman runs with docker/containers.conf (runc, cgroupfs, no
default ulimits, host network).

A failed build prints its failing step and last lines and exits 1; podman tags only a finished image, and the
script removes the build's dangling layers, so no half-built image is left under a tag. Exit 2: podman (or
debootstrap, or root) is missing, with the command that installs it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONTAINERS_CONF = ROOT / "docker" / "containers.conf"
VERSION = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
CPU_TAG, CUDA_TAG = f"localhost/pgsim/cpu:{VERSION}", f"localhost/pgsim/cuda:{VERSION}"
CUDA_BASE = "nvidia/cuda:13.0.1-runtime-ubuntu22.04"  # docker/cuda.Dockerfile's BASE
SUITE = "bookworm"
BASE_NAME = "localhost/pgsim-debian"
HOST_SOURCES = Path("/etc/apt/sources.list.d/debian.sources")
ENSURE_PODMAN = "scripts/ensure_podman.sh"

# What Debian's slim images do to a debootstrapped root (debuerreotype's --slimify and its apt settings).
SLIM_DPKG = """\
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/lintian/*
path-exclude /usr/share/linda/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
"""
_CLEAN = 'rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true'
SLIM_APT = {
    "docker-clean": f'DPkg::Post-Invoke {{ "{_CLEAN}"; }};\nAPT::Update::Post-Invoke {{ "{_CLEAN}"; }};\n'
                    'Dir::Cache::pkgcache "";\nDir::Cache::srcpkgcache "";\n',
    "docker-no-languages": 'Acquire::Languages "none";\n',
    "docker-gzip-indexes": 'Acquire::GzipIndexes "true";\n',
    "docker-autoremove-suggests": 'Apt::AutoRemove::SuggestsImportant "false";\n',
}
SLIM_PRUNE = ["usr/share/doc", "usr/share/man", "usr/share/groff", "usr/share/info", "usr/share/lintian",
              "usr/share/linda", "usr/share/locale"]


class ImageError(RuntimeError):
    """A one-line reason the image could not be built; exit code 1 (the build failed) or 2 (set-up missing)."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def podman_env() -> dict[str, str]:
    return {**os.environ, "CONTAINERS_CONF": str(CONTAINERS_CONF)}


def podman(*args: str, check: bool = True, capture: bool = True, timeout: float = 600,
           input: bytes | None = None) -> subprocess.CompletedProcess:
    out = subprocess.run(["podman", *args], env=podman_env(), capture_output=capture, timeout=timeout, input=input)
    if check and out.returncode != 0:
        tail = (out.stderr or b"").decode(errors="replace").strip().splitlines()[-1:] if capture else []
        raise ImageError(f"podman {args[0]} failed (exit {out.returncode}){': ' + tail[0] if tail else ''}")
    return out


def podman_problem() -> str | None:
    """Why podman cannot run containers here, as one line with the fix; None when it can."""
    if shutil.which("podman") is None:
        return f"podman is not installed: run {ENSURE_PODMAN} as root (Debian's podman, runc and debootstrap)"
    if os.geteuid() != 0:
        return "podman runs pgsim's containers as root here (rootless podman needs subuid ranges): run as root"
    if shutil.which("runc") is None:
        return f"runc is not installed (crun refuses this machine's cgroup layout): run {ENSURE_PODMAN} as root"
    try:
        out = podman("info", "--format", "{{.Host.OCIRuntime.Name}}", check=False, timeout=60)
    except subprocess.TimeoutExpired:
        return "`podman info` did not answer in 60 s"
    if out.returncode != 0:
        last = out.stderr.decode(errors="replace").strip().splitlines()[-1:] or ["no output"]
        return f"`podman info` fails with {CONTAINERS_CONF.relative_to(ROOT)}: {last[0]}"
    return None


def image_exists(tag: str) -> bool:
    return podman("image", "exists", tag, check=False, timeout=60).returncode == 0


def image_size(tag: str) -> int:
    return int(podman("image", "inspect", "--format", "{{.Size}}", tag).stdout.decode().strip())


# -- the Debian base --------------------------------------------------------------------------------------------------

def host_sources(path: Path = HOST_SOURCES) -> list[dict[str, str]]:
    """The deb822 stanzas of this machine's Debian apt sources (comments dropped): the stand-in base uses the same
    archive and suites as the host, so nothing here names a mirror."""
    if not path.is_file():
        raise ImageError(f"{path} is missing: the base is debootstrapped from the Debian archive this machine's apt "
                         "sources name (a deb822 debian.sources, as on Debian 12)", code=2)
    stanzas = []
    for block in re.split(r"\n\s*\n", path.read_text()):
        fields = dict(re.findall(r"^([A-Za-z-]+):\s*(.+?)\s*$", block, flags=re.M))
        if fields.get("URIs") and fields.get("Suites"):
            stanzas.append(fields)
    if not any(SUITE in stanza["Suites"].split() for stanza in stanzas):
        raise ImageError(f"{path} has no '{SUITE}' suite to debootstrap from", code=2)
    return stanzas


def sources_text(stanzas: list[dict[str, str]]) -> str:
    keys = ("Types", "URIs", "Suites", "Components", "Signed-By")
    return "\n".join("".join(f"{key}: {stanza[key]}\n" for key in keys if key in stanza) for stanza in stanzas)


def base_tag(stanzas: list[dict[str, str]]) -> str:
    """The base's tag: a digest of everything that makes it (suite, variant, slimming, apt sources)."""
    recipe = {"suite": SUITE, "variant": "minbase", "dpkg": SLIM_DPKG, "apt": SLIM_APT, "prune": SLIM_PRUNE,
              "sources": sources_text(stanzas)}
    digest = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:12]
    return f"{BASE_NAME}:{SUITE}-slim-{digest}"


def slim(root: Path, stanzas: list[dict[str, str]]) -> None:
    (root / "etc/dpkg/dpkg.cfg.d").mkdir(parents=True, exist_ok=True)
    (root / "etc/dpkg/dpkg.cfg.d/docker").write_text(SLIM_DPKG)
    for name, text in SLIM_APT.items():
        (root / "etc/apt/apt.conf.d" / name).write_text(text)
    for folder in SLIM_PRUNE:  # what the dpkg excludes keep out of later installs, out of debootstrap's too
        for path in (root / folder).glob("*"):
            if folder == "usr/share/doc":
                for item in sorted(path.rglob("*"), reverse=True):
                    if item.name != "copyright" and (item.is_file() or item.is_symlink()):
                        item.unlink()
            elif not (folder == "usr/share/locale" and path.name == "locale.alias"):
                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    (root / "etc/apt/sources.list").unlink(missing_ok=True)
    (root / "etc/apt/sources.list.d/debian.sources").write_text(sources_text(stanzas))
    for folder in ("var/cache/apt/archives", "var/lib/apt/lists"):
        for path in (root / folder).glob("*"):
            if path.is_file():
                path.unlink()
    for path in (root / "var/log").rglob("*"):
        if path.is_file():
            path.write_bytes(b"")


def make_base(rebuild: bool = False, log=print) -> str:
    stanzas = host_sources()
    tag = base_tag(stanzas)
    if image_exists(tag) and not rebuild:
        log(f"base {tag}: already here (made from this recipe before)")
        return tag
    if shutil.which("debootstrap") is None:
        raise ImageError(f"debootstrap is not installed: run {ENSURE_PODMAN} as root", code=2)
    mirror = next(stanza["URIs"].split()[0] for stanza in stanzas if SUITE in stanza["Suites"].split())
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="pgsim-base-") as folder:
        root = Path(folder) / "root"
        log(f"base {tag}: debootstrap --variant=minbase {SUITE} (this machine's Debian mirror)")
        out = subprocess.run(["debootstrap", "--variant=minbase", "--components=main", SUITE, str(root), mirror],
                             capture_output=True, text=True, timeout=1800)
        if out.returncode != 0:
            raise ImageError("debootstrap failed:\n" + "\n".join((out.stdout + out.stderr).splitlines()[-15:]))
        slim(root, stanzas)
        tar = subprocess.run(["tar", "--numeric-owner", "-C", str(root), "-cf", "-", "."], capture_output=True,
                             timeout=600, check=True)
        podman("import", "--change", 'CMD ["bash"]', "--message", f"debootstrap --variant=minbase {SUITE}",
               "-", tag, input=tar.stdout)
    log(f"base {tag}: made in {time.monotonic() - started:.0f} s, {image_size(tag) / 1e6:.0f} MB")
    return tag


# -- pip's indexes, as the host's pip sees them ------------------------------------------------------------------------

CERT_IN_BUILD = "/run/pgsim-host-ca.pem"


CONSTRAINTS_IN_BUILD = "/run/pgsim-constraints"


@dataclass
class PipSources:
    options: list[str]  # pip options naming the host's indexes and find-links
    mounts: list[Path]  # host folders the build mounts read-only at the same path (a CA file at CERT_IN_BUILD)
    constraints: Path | None = None  # a folder holding constraints.txt, mounted at CONSTRAINTS_IN_BUILD

    def build_args(self) -> list[str]:
        volumes = [f"--volume={path}:{CERT_IN_BUILD if path.is_file() else path}:ro" for path in self.mounts]
        options = list(self.options)
        if self.constraints is not None:
            # The file's digest in its path: a build argument is part of each layer's cache key, a mount's content
            # is not, so new versions on the host rebuild the layers that installed the old ones.
            digest = hashlib.sha256((self.constraints / "constraints.txt").read_bytes()).hexdigest()[:12]
            volumes.append(f"--volume={self.constraints}:{CONSTRAINTS_IN_BUILD}-{digest}:ro")
            options += ["--constraint", f"{CONSTRAINTS_IN_BUILD}-{digest}/constraints.txt"]
        return [*volumes, "--build-arg", "PIP_OPTIONS=" + " ".join(options)]


def freeze_constraints(folder: Path, python: str = sys.executable) -> Path:
    """Every package of this environment (make install's venv) at its installed version, as pip constraints: the
    image resolves pyproject's pins to the same transitive versions as the host, so both compute the same rows
    (and pip does not backtrack through releases the host never chose). Editable installs (pgsim) are left out."""
    out = subprocess.run([python, "-m", "pip", "freeze", "--exclude-editable"], capture_output=True, text=True,
                         timeout=120, check=True)
    lines = [line for line in out.stdout.splitlines() if re.match(r"^[A-Za-z0-9][A-Za-z0-9._-]*==\S+$", line)]
    (folder / "constraints.txt").write_text("\n".join(lines) + "\n")
    return folder


def host_pip_sources(python: str = sys.executable) -> PipSources:
    """Every index-url, extra-index-url and find-links of this machine's pip configuration (files and
    environment); local ones are mounted. An index in a folder `.../simple` mounts its parent, where such a
    layout keeps the files its pages link to."""
    out = subprocess.run([python, "-m", "pip", "config", "list"], capture_output=True, text=True, timeout=60)
    settings: dict[str, list[str]] = {}
    for line in out.stdout.splitlines():
        match = re.match(r"^[^.]*\.(index-url|extra-index-url|find-links|cert|default-timeout)='(.*)'$", line.strip())
        if match:
            for value in match.group(2).split():
                settings.setdefault(match.group(1), [])
                if value not in settings[match.group(1)]:
                    settings[match.group(1)].append(value)
    options, mounts = [], []
    if settings.get("cert") and Path(settings["cert"][0]).is_file():
        # The CA bundle the host's pip trusts (a proxy's own CA, say), mounted beside the image's own bundle.
        options += ["--cert", CERT_IN_BUILD]
        mounts.append(Path(settings["cert"][0]))
    if settings.get("default-timeout"):
        options += ["--timeout", settings["default-timeout"][0]]
    for key in ("index-url", "extra-index-url", "find-links"):
        for value in settings.get(key, []):
            options += [f"--{key}", value]
            local = value.removeprefix("file://")
            if local.startswith("/"):
                folder = Path(local)
                folder = folder.parent if folder.name == "simple" else folder
                if folder.exists() and folder not in mounts:
                    mounts.append(folder)
    return PipSources(options, mounts)


# -- the build -------------------------------------------------------------------------------------------------------

def failing_step(lines: Sequence[str]) -> str:
    steps = [line for line in lines if re.match(r"^STEP \d+/\d+:", line)]
    return steps[-1] if steps else "(before the first step)"


def build(dockerfile: Path, tag: str, base: str | None, build_args: Sequence[str] = (), log=print,
          context: Path = ROOT) -> float:
    """podman build from `context` (the repository root); the build's output goes to a log named after the tag.
    Returns the build's seconds. On failure: ImageError with the failing step and the last lines."""
    ignore = dockerfile.with_name(dockerfile.name + ".dockerignore")
    command = ["podman", "build", "--runtime", "runc", "--network", "host", "--layers", "--force-rm",
               "-f", str(dockerfile), "--ignorefile", str(ignore), "-t", tag, *build_args]
    if base:
        command += ["--build-arg", f"BASE={base}"]
    command.append(str(context))
    log_path = Path(tempfile.gettempdir()) / f"pgsim-image-{tag.rsplit('/', 1)[-1].replace(':', '-')}.log"
    log(f"building {tag} from {dockerfile.name} (log: {log_path})")
    started = time.monotonic()
    lines: list[str] = []
    with log_path.open("w") as sink:
        process = subprocess.Popen(command, env=podman_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                   text=True, bufsize=1)
        assert process.stdout is not None
        for line in process.stdout:
            sink.write(line)
            lines.append(line.rstrip("\n"))
            if re.match(r"^STEP \d+/\d+:", line):
                log(f"  {line.rstrip()[:110]}")
        code = process.wait()
    seconds = time.monotonic() - started
    if code != 0:
        podman("image", "prune", "--force", check=False)  # this build's dangling layers; nothing tagged
        tail = "\n".join(f"    {line}" for line in lines[-20:])
        raise ImageError(f"podman build of {tag} failed at {failing_step(lines)} (exit {code}, {seconds:.0f} s; "
                         f"full log {log_path}); its last lines:\n{tail}")
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    build_parser = commands.add_parser("build", help="build the CPU image (--cuda: the CUDA image)")
    build_parser.add_argument("--cuda", action="store_true")
    build_parser.add_argument("--base", help="a base image already here instead of the debootstrapped one")
    build_parser.add_argument("--tag")
    build_parser.add_argument("--rebuild-base", action="store_true")
    commands.add_parser("check", help="exit 0 if podman can build and run the images here, else say why (exit 2)")
    base_parser = commands.add_parser("base", help="only make (or find) the Debian base")
    base_parser.add_argument("--rebuild-base", action="store_true")
    args = parser.parse_args(argv)
    try:
        problem = podman_problem()
        if problem:
            raise ImageError(problem, code=2)
        if args.command == "check":
            print(f"podman can run containers here (settings: {CONTAINERS_CONF.relative_to(ROOT)})")
            return 0
        if args.command == "base":
            print(make_base(args.rebuild_base))
            return 0
        pip = host_pip_sources()
        pip.constraints = freeze_constraints(Path(tempfile.mkdtemp(prefix="pgsim-constraints-")))
        if args.cuda:
            base = args.base
            if base is None and not image_exists(CUDA_BASE):
                # No registry: every step after FROM on the Debian stand-in, tagged as such (docker/cuda.Dockerfile).
                base = make_base(args.rebuild_base)
                print(f"{CUDA_BASE} is not here and cannot be pulled: building cuda.Dockerfile's steps on {base}; "
                      "the image has no CUDA base runtime and no GPU checks ran")
            tag = args.tag or (CUDA_TAG if base is None else f"{CUDA_TAG}-on-debian")
            seconds = build(ROOT / "docker" / "cuda.Dockerfile", tag, base, pip.build_args())
        else:
            tag = args.tag or CPU_TAG
            base = args.base or make_base(args.rebuild_base)
            seconds = build(ROOT / "docker" / "cpu.Dockerfile", tag, base, pip.build_args())
        print(f"built {tag} in {seconds:.0f} s: {image_size(tag) / 1e9:.2f} GB")
        return 0
    except ImageError as error:
        print(f"error: {error}", file=sys.stderr)
        return error.code
    except subprocess.TimeoutExpired as error:
        print(f"error: {' '.join(map(str, error.cmd))[:120]} did not finish in {error.timeout:.0f} s", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
