"""docker/: no Docker engine, cloud or Kubernetes here, so every file is parsed and checked against pyproject.toml,
Ray's own cluster-config validation and the real `pgsim` CLI. Each checker is also shown to catch a broken copy."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from importlib import util as import_util
from pathlib import Path

import pytest
import typer
import yaml
from packaging.specifiers import SpecifierSet

from pgsim.orchestrator.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
CPU, CUDA = DOCKER / "cpu.Dockerfile", DOCKER / "cuda.Dockerfile"
LAUNCHER, RAYJOB = DOCKER / "ray-cluster-aws.yaml", DOCKER / "rayjob-paper-131k.yaml"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
IMAGE_TAG = PYPROJECT["version"]


# -- parsers ---------------------------------------------------------------------------------------------------------

@dataclass
class Instruction:
    keyword: str
    arguments: str
    line: int


def parse_dockerfile(text: str) -> list[Instruction]:
    """Instructions with their continuation lines joined (comment lines inside a continuation are dropped, as
    Docker does)."""
    instructions, pending, start = [], "", 0
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if pending and line.startswith("#"):
            continue
        start = start or number
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        keyword, _, arguments = (pending + line).strip().partition(" ")
        instructions.append(Instruction(keyword.upper(), arguments.strip(), start))
        pending, start = "", 0
    assert not pending, "the Dockerfile ends inside a continuation"
    return instructions


def base_images(instructions: list[Instruction]) -> list[str]:
    """Every FROM's image, an `ARG NAME=default` before the first FROM standing in for `${NAME}`."""
    defaults = {}
    for item in instructions:
        if item.keyword == "FROM":
            break
        if item.keyword == "ARG" and "=" in item.arguments:
            name, _, value = item.arguments.partition("=")
            defaults[name.strip()] = value.strip()
    images = [next(word for word in item.arguments.split() if not word.startswith("--"))
              for item in instructions if item.keyword == "FROM"]
    return [re.sub(r"\$\{?(\w+)\}?", lambda match: defaults.get(match.group(1), match.group(0)), image)
            for image in images]


def unpinned_images(images: list[str]) -> list[str]:
    """Images without an exact tag: no tag, `latest`, or a bare major such as `python:3` (Debian's point releases,
    `debian:12.11-slim`, are exact)."""
    bad = []
    for image in images:
        name, _, tag = image.rpartition(":") if ":" in image.split("/")[-1] else (image, "", "")
        if not tag or tag == "latest" or not re.match(r"^\d+\.\d+(\.\d+)?(-|$)", tag):
            bad.append(image)
    return bad


def shell_segments(command: str) -> list[list[str]]:
    """Simple commands of a shell line (split at && ; | &), each as words; a word that is itself a quoted
    command line (`ray exec CFG 'pgsim run ...'`) contributes its own segments too."""
    lexer = shlex.shlex(command, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    segments, current, nested = [], [], []
    for word in lexer:
        if word and set(word) <= set("&;|()"):
            segments.append(current)
            current = []
            continue
        current.append(word)
        if " " in word and "pgsim" in word:
            nested.extend(shell_segments(word))
    segments.append(current)
    return [segment for segment in segments if segment] + nested


def normalize(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def requirement_pins(requirements: list[str]) -> dict[str, str]:
    """`ray[default]==2.61.0` -> {"ray": "2.61.0"}."""
    pins = {}
    for requirement in requirements:
        match = re.match(r"^([A-Za-z0-9._-]+)(?:\[[^\]]*\])?==([^\s;]+)$", requirement.strip())
        assert match, f"pyproject dependency {requirement!r} is not an exact pin"
        pins[normalize(match.group(1))] = match.group(2)
    return pins


def pip_installs(instructions: list[Instruction]) -> list[list[str]]:
    """The arguments of every `pip install` in RUN instructions, options dropped."""
    installs = []
    for item in instructions:
        if item.keyword != "RUN":
            continue
        for words in shell_segments(item.arguments):
            if words[:2] == ["pip", "install"] or words[1:4] == ["-m", "pip", "install"]:
                arguments = words[words.index("install") + 1:]
                kept, skip = [], False
                for word in arguments:
                    if skip or word.startswith("-") or "$" in word:
                        skip = word in ("-r", "--requirement")  # the file pyproject's pins were written to
                        continue
                    kept.append(word)
                installs.append(kept)
    return installs


def pin_mismatches(dockerfile_text: str, pins: dict[str, str]) -> list[str]:
    """Every `pip install NAME==VERSION` must be the pin of pyproject.toml; a name pyproject does not pin is
    flagged too, and so is an unpinned name (other than the project itself, `.`)."""
    problems = []
    for arguments in pip_installs(parse_dockerfile(dockerfile_text)):
        for argument in arguments:
            if argument == "." or argument.startswith("/"):  # the project itself (its folder)
                continue
            name, _, version = argument.partition("==")
            name = normalize(re.sub(r"\[.*\]", "", name))
            if not version:
                problems.append(f"{argument}: not pinned")
            elif pins.get(name) != version:
                problems.append(f"{argument}: pyproject.toml pins {name}=={pins.get(name)}")
    return problems


def installs_project(instructions: list[Instruction]) -> bool:
    copies_pyproject = any(item.keyword == "COPY" and "pyproject.toml" in item.arguments.split()
                           for item in instructions)
    return copies_pyproject and any(argument == "." or argument.startswith("/usr/src/pgsim")
                                    for arguments in pip_installs(instructions) for argument in arguments)


def environment(instructions: list[Instruction]) -> dict[str, str]:
    values = {}
    for item in instructions:
        if item.keyword == "ENV":
            for word in shlex.split(item.arguments):
                key, _, value = word.partition("=")
                values[key] = value
    return values


def cli_problems(words: list[str]) -> list[str]:
    """A `pgsim` invocation must name a real command and real options, and any dags/ file it names must exist."""
    commands = typer.main.get_command(app).commands
    name = words[1] if len(words) > 1 else ""
    if name not in commands:
        return [f"pgsim {name}: no such command (have {sorted(commands)})"]
    options = {option for param in commands[name].params for option in param.opts + param.secondary_opts}
    problems = [f"pgsim {name} {word}: no such option" for word in words[2:]
                if word.startswith("-") and word.split("=")[0] not in options]
    problems += [f"pgsim {name}: {word} does not exist" for word in words[2:]
                 if word.startswith("dags/") and not (ROOT / word).is_file()]
    return problems


def pgsim_invocations(commands: list[str]) -> list[list[str]]:
    return [words for command in commands for words in shell_segments(command) if words[0] == "pgsim"]


def strings_in(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, dict):
        return [text for value in node.values() for text in strings_in(value)]
    if isinstance(node, list):
        return [text for value in node for text in strings_in(value)]
    return []


def readme_commands(text: str) -> list[str]:
    blocks = re.findall(r"```bash\n(.*?)```", text, flags=re.S)
    return [line for block in blocks for line in block.splitlines() if line.strip()]


def dockerfile_commands(instructions: list[Instruction]) -> list[str]:
    commands = []
    for item in instructions:
        if item.keyword in ("CMD", "ENTRYPOINT"):
            commands.append(shlex.join(json.loads(item.arguments)))
        elif item.keyword == "RUN":
            commands.append(item.arguments)
    return commands


SECRET_PATTERNS = [
    (re.compile(r"\b(?:AKIA|ASIA)[A-Z0-9]{16}\b"), "an AWS access key id"),
    (re.compile(r"(?<![A-Za-z0-9/+])(?=[A-Za-z0-9/+]*[a-z])(?=[A-Za-z0-9/+]*[A-Z])(?=[A-Za-z0-9/+]*\d)"
                r"[A-Za-z0-9/+]{40}(?![A-Za-z0-9/+=])"), "a 40-character secret-key-looking string"),
    (re.compile(r"(?i)(?:password|passwd|secret_access_key|secret)[ \t]*[:=][ \t]*[\"']?(?!\$|<|\.\.\.)[^\s\"',}]{3,}"),
     "a literal password or secret"),
    (re.compile(r"://[^/\s:@]+:(?!<password>@|\.\.\.@|\$)[^@\s/]+@"), "a URL with a password"),
]


def secret_findings(text: str) -> list[str]:
    return [f"line {text.count(chr(10), 0, match.start()) + 1}: {label}"
            for pattern, label in SECRET_PATTERNS for match in pattern.finditer(text)]


def ray_start_flags(command: str) -> dict[str, str]:
    words = next(words for words in shell_segments(command) if words[:2] == ["ray", "start"])
    flags = {}
    for word in words[2:]:
        key, _, value = word.partition("=")
        flags[key] = value or "true"
    return flags


def rayjob_documents() -> tuple[dict, dict]:
    documents = {document["kind"]: document for document in yaml.safe_load_all(RAYJOB.read_text())}
    return documents["RayJob"], documents["ServiceAccount"]


# -- Dockerfiles ------------------------------------------------------------------------------------------------------

def test_dockerfile_parser_joins_continuations_and_drops_comments():
    parsed = parse_dockerfile("# top\nFROM a:1.2.3 AS x\nRUN one \\\n  # inside\n  && two\nCMD [\"pgsim\"]\n")
    assert [(item.keyword, item.arguments, item.line) for item in parsed] == [
        ("FROM", "a:1.2.3 AS x", 2), ("RUN", "one  && two", 3), ("CMD", '["pgsim"]', 6)]


@pytest.mark.parametrize("dockerfile", [CPU, CUDA])
def test_base_images_are_pinned(dockerfile):
    images = base_images(parse_dockerfile(dockerfile.read_text()))
    assert images and unpinned_images(images) == []
    assert unpinned_images(["python:latest", "python", "python:3", "nvidia/cuda:13.0.1-runtime-ubuntu22.04"]) == [
        "python:latest", "python", "python:3"]


def test_cpu_image_is_bookworm_with_backports_mesa():
    instructions = parse_dockerfile(CPU.read_text())
    (image,) = base_images(instructions)
    assert image.startswith("debian:12.")  # Debian 12 is bookworm
    runs = " ".join(item.arguments for item in instructions if item.keyword == "RUN")
    assert "Suites: bookworm-backports" in runs
    assert re.search(r"apt-get install [^;]*-t bookworm-backports mesa-vulkan-drivers", runs)
    assert re.search(r'dpkg --compare-versions "\$mesa" ge 24\.3', runs)


def test_cuda_image_matches_torch_cuda_and_asks_for_graphics():
    instructions = parse_dockerfile(CUDA.read_text())
    (image,) = base_images(instructions)
    match = re.match(r"^nvidia/cuda:(\d+)\.(\d+)\.\d+-runtime-(ubuntu|debian)", image)
    assert match, image
    torch_version = Path(import_util.find_spec("torch").submodule_search_locations[0], "version.py").read_text()
    torch_cuda = re.search(r"^cuda: .*= '(\d+)\.(\d+)'", torch_version, flags=re.M)
    assert torch_cuda, "the environment's torch is not a CUDA build: the CUDA base cannot be checked against it"
    assert (int(match.group(1)), int(match.group(2))) >= tuple(map(int, torch_cuda.groups()))
    assert int(match.group(1)) == int(torch_cuda.group(1))
    capabilities = environment(instructions)["NVIDIA_DRIVER_CAPABILITIES"].split(",")
    assert {"graphics", "compute", "utility"} <= set(capabilities)
    runs = " ".join(item.arguments for item in instructions if item.keyword == "RUN")
    assert "/usr/share/vulkan/icd.d/nvidia_icd.json" in runs and "libGLX_nvidia.so.0" in runs


def test_images_python_satisfies_requires_python():
    wanted = SpecifierSet(PYPROJECT["requires-python"])
    cpu = parse_dockerfile(CPU.read_text())
    (cpu_image,) = base_images(cpu)
    assert re.match(r"debian:12\.\d+-slim$", cpu_image), cpu_image  # Debian 12's python3 is 3.11
    assert "python3 -m venv /opt/venv" in " ".join(item.arguments for item in cpu if item.keyword == "RUN")
    assert "3.11.2" in wanted
    cuda_runs = " ".join(item.arguments for item in parse_dockerfile(CUDA.read_text()) if item.keyword == "RUN")
    assert "python3.11 -m venv" in cuda_runs and "3.11.0" in wanted


@pytest.mark.parametrize("dockerfile", [CPU, CUDA])
def test_pip_pins_equal_pyproject_and_the_package_is_installed(dockerfile):
    pins = requirement_pins(PYPROJECT["dependencies"])
    text = dockerfile.read_text()
    assert pin_mismatches(text, pins) == []
    instructions = parse_dockerfile(text)
    first = pip_installs(instructions)[0]
    assert first == ["torch==2.14.1", "torchvision==0.29.1"] == [f"{n}=={pins[n]}" for n in ("torch", "torchvision")]
    assert installs_project(instructions)
    assert any("docker/verify_image.py" in command for command in dockerfile_commands(instructions))


def test_pin_checker_catches_a_drifted_copy(tmp_path):
    pins = requirement_pins(PYPROJECT["dependencies"])
    drifted = CPU.read_text().replace("torch==2.14.1", "torch==2.14.0")
    drifted = drifted.replace("--no-deps /usr/src/pgsim", "--no-deps /usr/src/pgsim rich")
    (tmp_path / "cpu.Dockerfile").write_text(drifted)
    problems = pin_mismatches((tmp_path / "cpu.Dockerfile").read_text(), pins)
    assert problems == ["torch==2.14.0: pyproject.toml pins torch==2.14.1", "rich: not pinned"]
    assert requirement_pins(["ray[default]==2.61.0", "Mani_Skill==3.0.1"]) == {"ray": "2.61.0", "mani-skill": "3.0.1"}


def test_verify_image_passes_here_and_fails_on_a_drifted_pin(tmp_path):
    script = [sys.executable, str(DOCKER / "verify_image.py"), "--pyproject"]
    passed = subprocess.run(script + [str(ROOT / "pyproject.toml")], capture_output=True, text=True, timeout=60)
    assert passed.returncode == 0, passed.stderr
    drifted = tmp_path / "pyproject.toml"
    drifted.write_text((ROOT / "pyproject.toml").read_text().replace('"duckdb==2.0.1"', '"duckdb==1.9.9"'))
    failed = subprocess.run(script + [str(drifted)], capture_output=True, text=True, timeout=60)
    assert failed.returncode == 2
    assert failed.stderr.strip() == "duckdb 2.0.1 is installed but pyproject.toml pins duckdb==1.9.9"


# -- pgsim commands named anywhere -----------------------------------------------------------------------------

def every_pgsim_invocation() -> dict[str, list[list[str]]]:
    found = {path.name: pgsim_invocations(dockerfile_commands(parse_dockerfile(path.read_text())))
             for path in (CPU, CUDA)}
    for path in (LAUNCHER, RAYJOB):
        found[path.name] = pgsim_invocations([text for document in yaml.safe_load_all(path.read_text())
                                              for text in strings_in(document) if "pgsim " in text])
    found["README.md"] = pgsim_invocations(readme_commands((DOCKER / "README.md").read_text()))
    return found


def test_every_pgsim_invocation_is_a_real_command_with_real_options_and_dags():
    found = every_pgsim_invocation()
    assert {name: [cli_problems(words) for words in invocations if cli_problems(words)]
            for name, invocations in found.items()} == {name: [] for name in found}
    assert ["pgsim", "validate", "dags/paper-131k.yaml"] in found["cpu.Dockerfile"]
    named = {words[1] for invocations in found.values() for words in invocations}
    assert {"run", "submit", "jobs", "logs", "validate"} <= named


def test_cli_checker_catches_unknown_commands_options_and_dags():
    assert cli_problems(["pgsim", "launch"])[0].startswith("pgsim launch: no such command")
    assert cli_problems(["pgsim", "run", "dags/nope.yaml", "--store", "s3://b/p", "--bucket", "b"]) == [
        "pgsim run --bucket: no such option", "pgsim run: dags/nope.yaml does not exist"]
    assert shell_segments("ray exec c.yaml 'cd /x && pgsim run dags/toy.yaml'; ls") == [
        ["ray", "exec", "c.yaml", "cd /x && pgsim run dags/toy.yaml"], ["ls"], ["cd", "/x"],
        ["pgsim", "run", "dags/toy.yaml"]]


# -- cluster configs ---------------------------------------------------------------------------------------------------

def test_launcher_config_passes_rays_validation_and_uses_the_images():
    from ray.autoscaler._private.util import prepare_config, validate_config

    config = yaml.safe_load(LAUNCHER.read_text())
    validate_config(prepare_config(config))
    assert config["docker"]["image"] == f"pgsim/cpu:{IMAGE_TAG}"
    assert config["available_node_types"]["ray.worker.gpu"]["docker"]["worker_image"] == f"pgsim/cuda:{IMAGE_TAG}"
    broken = dict(config, head_start_ray_command=config["head_start_ray_commands"])  # a misspelt key
    with pytest.raises(Exception, match="head_start_ray_command"):
        validate_config(prepare_config(broken))


def test_launcher_and_rayjob_serve_the_jobs_api_on_one_port():
    config = yaml.safe_load(LAUNCHER.read_text())
    head = ray_start_flags(" ".join(config["head_start_ray_commands"]))
    worker = ray_start_flags(" ".join(config["worker_start_ray_commands"]))
    assert "--head" in head and head["--include-dashboard"] == "true"
    assert worker["--address"] == f"$RAY_HEAD_IP:{head['--port']}"
    rayjob, _ = rayjob_documents()
    params = rayjob["spec"]["rayClusterSpec"]["headGroupSpec"]["rayStartParams"]
    assert params["dashboard-port"] == head["--dashboard-port"] == "8265"
    assert params["dashboard-host"] == "0.0.0.0"  # HTTPMode: the operator reaches the Jobs API through the Service
    head_container = rayjob["spec"]["rayClusterSpec"]["headGroupSpec"]["template"]["spec"]["containers"][0]
    assert {"containerPort": 8265, "name": "dashboard"} in head_container["ports"]
    # The launcher's dashboard is on the head's loopback: the README reaches it through `ray dashboard`'s tunnel.
    submits = [words for words in every_pgsim_invocation()["README.md"] if words[1] == "submit"]
    assert head["--dashboard-host"] == "127.0.0.1"
    assert submits and all(words[words.index("--address") + 1] == f"http://127.0.0.1:{head['--dashboard-port']}"
                           for words in submits)
    assert any(words[2] == "dags/paper-131k.yaml" and words[words.index("--store") + 1].startswith("s3://")
               for words in submits)


def test_rayjob_runs_the_paper_grid_on_the_pinned_ray_with_secret_backed_credentials():
    rayjob, account = rayjob_documents()
    assert rayjob["apiVersion"] == "ray.io/v1"
    cluster = rayjob["spec"]["rayClusterSpec"]
    assert cluster["rayVersion"] == requirement_pins(PYPROJECT["dependencies"])["ray"]
    (run,) = pgsim_invocations([rayjob["spec"]["entrypoint"]])
    assert run == ["pgsim", "run", "dags/paper-131k.yaml", "--address", "auto", "--store", "s3://BUCKET/PREFIX",
                   "--ledger", "$PGSIM_LEDGER"]
    assert '--ledger "$PGSIM_LEDGER"' in rayjob["spec"]["entrypoint"]
    assert rayjob["spec"]["submissionMode"] == "HTTPMode"  # the variable expands on the head, not in a submitter
    pods = [cluster["headGroupSpec"]["template"]["spec"]] + [group["template"]["spec"]
                                                             for group in cluster["workerGroupSpecs"]]
    assert len(pods) >= 2
    for pod in pods:
        assert pod["serviceAccountName"] == account["metadata"]["name"]
        (container,) = pod["containers"]
        assert container["image"] == f"pgsim/cpu:{IMAGE_TAG}"
        for variable in container.get("env", []):
            if re.search(r"KEY|SECRET|PASSWORD|TOKEN|LEDGER", variable["name"]):
                assert "value" not in variable and "secretKeyRef" in variable["valueFrom"], variable
    head_env = {variable["name"]: variable for variable in pods[0]["containers"][0]["env"]}
    assert head_env["PGSIM_LEDGER"]["valueFrom"]["secretKeyRef"]["name"] == "pgsim-ledger"
    assert account["metadata"]["annotations"]["eks.amazonaws.com/role-arn"].endswith(":role/pgsim-store")


# -- secrets ----------------------------------------------------------------------------------------------------------

def test_no_file_in_docker_holds_a_secret():
    files = sorted(path for path in DOCKER.iterdir() if path.is_file())
    assert len(files) >= 8
    assert {path.name: secret_findings(path.read_text()) for path in files} == {path.name: [] for path in files}


def test_secret_scanner_catches_keys_passwords_and_url_passwords():
    key_id = "AKIA" + "QWERTYUIOPASDFGH"
    secret_key = "wJalrXUtnFEMI" + "K7MDENGbPxRfiCY" + "EXAMPLEKEY12"
    text = "\n".join([f"AWS_ACCESS_KEY_ID={key_id}", f"aws_secret_access_key: {secret_key}", "password: hunter22",
                      "url: postgresql://pgsim:hunter22@db/pgsim", "ok: postgresql://pgsim:<password>@db/pgsim",
                      'ok: --ledger "$PGSIM_LEDGER"', "ok: password: $PGPASSWORD"])
    assert secret_findings(text) == ["line 1: an AWS access key id",
                                     "line 2: a 40-character secret-key-looking string",
                                     "line 2: a literal password or secret", "line 3: a literal password or secret",
                                     "line 4: a URL with a password"]
