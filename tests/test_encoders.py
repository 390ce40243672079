"""The audit's frozen encoders: the real open_clip ViT-B-32 path with a checkpoint saved from a random model, the
shipped EfficientNet-Lite0 on the toy's rendered frames, frame_diff by hand, and bad encoder settings refused by
`pgsim validate` in one line, exit 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from pgsim.workers.audit.efficientnet_lite import EfficientNetLite0
from pgsim.workers.audit.encoders import FrameDiffEncoder, check_encoder, load_encoder, shipped_weights_path
from pgsim.workers.envs.point_mass import render_scene

pytestmark = [pytest.mark.slow]

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing here may reach a model hub (pretrained=None throughout)
PGSIM = [sys.executable, "-m", "pgsim.orchestrator"]


@pytest.fixture(scope="module")
def clip_model():
    import open_clip

    torch.manual_seed(0)
    return open_clip.create_model("ViT-B-32", pretrained=None).eval()


@pytest.fixture(scope="module")
def clip_file(tmp_path_factory, clip_model):
    """The random model's weights as a user might save them: fp16, under "state_dict", with the full model's
    "visual." names (the text tower left out to keep the file small; it is never read)."""
    path = tmp_path_factory.mktemp("clip") / "clip random.pt"
    torch.save({"state_dict": {f"visual.{key}": value.half()
                               for key, value in clip_model.visual.state_dict().items()}}, path)
    return path


@pytest.fixture(scope="module")
def vit_b_16():
    """The first tensors of a ViT-B-16 image tower (16-pixel patches: 197 positions), by shape: building the whole
    random model to take two of its tensors cost ~10 s of the suite, and only their shapes are checked."""
    return {"visual.class_embedding": torch.zeros(768), "visual.positional_embedding": torch.zeros(197, 768)}


def scenes(size: int) -> np.ndarray:
    """(1, 5, size, size, 3): a reset placeholder, the mass resting at the start, the same a hair further on, the
    mass crossing the goal band at full speed (motion-blurred), and resting inside the band."""
    return render_scene(np.array([0.0, 0.0, 0.03, 1.1, 1.1]), np.array([0.0, 0.0, 0.0, 1.7, 0.0]), size)[None]


def test_clip_checkpoint_saved_from_a_random_model_embeds_as_open_clip_does(clip_file, clip_model):
    """The fp16 file is loaded as float32 into the image tower; our batched preprocessing gives open_clip's own
    PIL pipeline's embedding (its model given the same fp16-rounded weights)."""
    import open_clip
    from PIL import Image

    reference_model = clip_model  # rounded to the file's fp16 values (idempotent: the file stays the same)
    reference_model.visual.load_state_dict({key: value.half().float()
                                            for key, value in clip_model.visual.state_dict().items()})
    frames = scenes(64)[:, :3]

    encoder = load_encoder("clip", clip_checkpoint=str(clip_file), batch=2)
    ours = encoder.embed_episodes(frames)
    assert encoder.name == "clip" and encoder.dim == 512 and ours.shape == (1, 2, 512) and ours.dtype == np.float32
    assert np.allclose(np.linalg.norm(ours, axis=-1), 1.0, atol=1e-5)
    preprocess = open_clip.image_transform(224, is_train=False, mean=open_clip.OPENAI_DATASET_MEAN,
                                           std=open_clip.OPENAI_DATASET_STD)
    with torch.no_grad():
        batch = torch.stack([preprocess(Image.fromarray(frame)) for frame in frames[0, 1:]])
        reference = reference_model.encode_image(batch, normalize=True).numpy()
    # random CLIP maps every image near one direction: two different frames differ by ~2e-3, skipping the
    # normalization by ~6e-3, PIL's bicubic vs ours by ~3e-5
    assert np.abs(ours[0] - reference).max() < 5e-4


def test_shipped_encoder_tells_scenes_apart_more_than_two_views_of_one_scene():
    encoder = load_encoder("efficientnet_lite0", batch=3)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        vectors = encoder.embed_episodes(scenes(64))[0]
        # the same bits whatever thread count the worker runs torch with (oneDNN's rounding depends on it), and
        # the worker's setting is left as it was
        torch.set_num_threads(2)
        assert np.array_equal(vectors, encoder.embed_episodes(scenes(64))[0]) and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert vectors.shape == (4, 1280) and vectors.dtype == np.float32 and encoder.dim == 1280
    distance = lambda a, b: float(np.linalg.norm(vectors[a] - vectors[b]))  # noqa: E731
    same = distance(0, 1)
    assert same < 0.5 * min(distance(0, 2), distance(0, 3), distance(2, 3)), (same, distance(0, 2), distance(2, 3))


def test_efficientnet_lite0_with_the_shipped_weights_classifies_a_photo():
    """Architecture, TF "SAME" padding, BatchNorm epsilon and the [-1, 1] input scaling together: matplotlib's
    sample photo of Grace Hopper in uniform is ImageNet class 652, "military uniform"."""
    import matplotlib
    from PIL import Image

    state = torch.load(shipped_weights_path(), map_location="cpu", weights_only=True)
    model = EfficientNetLite0()
    model.load_state_dict(state, strict=True)
    assert set(model.state_dict()) == set(state)
    photo = Image.open(os.path.join(matplotlib.get_data_path(), "sample_data", "grace_hopper.jpg")).convert("RGB")
    encoder = load_encoder("efficientnet_lite0")
    pixels = torch.from_numpy(np.asarray(photo).copy())[None]  # 600 x 512: resized and center-cropped to 224
    with torch.no_grad():
        inputs = encoder._preprocess(pixels, 224)  # the training crops' size (the audit embeds at 128)
        logits = model.eval()._fc(model.features(inputs))
        # the encoder's network (BatchNorm folded into the convolutions, channels-last) is the same function
        folded = encoder.network(inputs.contiguous(memory_format=torch.channels_last))
        assert torch.allclose(folded, model.features(inputs), rtol=1e-4, atol=1e-4)
        assert int(model._fc(folded).argmax()) == 652
    assert int(logits.argmax()) == 652, logits.topk(5)


def test_frame_diff_by_hand():
    frames = np.zeros((1, 3, 32, 32, 3), np.uint8)
    frames[0, 1, :2, :2] = 255  # the top-left cell (2 x 2 pixels of a 16 x 16 grid) turns white ...
    frames[0, 2, :2, :1] = 255  # ... then half of it goes dark again
    vectors = FrameDiffEncoder().embed_episodes(frames)
    assert vectors.shape == (1, 2, 256) and vectors.dtype == np.float32
    assert vectors[0, 0, 0] == pytest.approx(1.0) and vectors[0, 1, 0] == pytest.approx(0.5)
    assert not vectors[0, :, 1:].any()


def test_check_encoder_names_the_first_key_of_another_architecture(tmp_path, clip_file, vit_b_16):
    torch.save({key: vit_b_16[key] for key in ("visual.class_embedding", "visual.positional_embedding")},
               tmp_path / "vit-b-16.pt")
    torch.save({"visual.class_embedding": vit_b_16["visual.class_embedding"]}, tmp_path / "truncated.pt")
    assert check_encoder("clip", str(clip_file)) is None
    assert check_encoder("clip", str(clip_file), "ViT-B-32-quickgelu") is None  # same keys: QuickGELU is no weight
    assert check_encoder("frame_diff") is None and check_encoder("efficientnet_lite0") is None
    problems = {name: check_encoder("clip", str(tmp_path / name)) for name in ("vit-b-16.pt", "truncated.pt")}
    assert problems["vit-b-16.pt"].endswith("vit-b-16.pt is not open_clip ViT-B-32 weights: "
                                            "visual.positional_embedding has shape (197, 768), ViT-B-32 has (50, 768)")
    assert problems["truncated.pt"].endswith("truncated.pt is not open_clip ViT-B-32 weights: it has no "
                                             "visual.positional_embedding")
    assert "it has no visual.class_embedding" in check_encoder("clip", shipped_weights_path())  # another network
    assert check_encoder("resnet50") == ("unknown encoder 'resnet50'; expected one of clip, efficientnet_lite0, "
                                         "frame_diff")
    assert "needs its weights" in check_encoder("clip", None)
    with pytest.warns(FutureWarning):  # torch.jit.script is deprecated, but TorchScript is what OpenAI released
        torch.jit.script(torch.nn.Linear(2, 2)).save(str(tmp_path / "scripted.pt"))
    assert check_encoder("clip", str(tmp_path / "scripted.pt")).endswith(
        "scripted.pt is not a state dict that torch.load(weights_only=True) reads (a TorchScript archive, as OpenAI "
        "released CLIP); save its state dict once, e.g. torch.save(torch.jit.load(FILE, map_location='cpu')"
        ".state_dict(), OUT) for OpenAI's file (clip_model: ViT-B-32-quickgelu)")


def write_audit_spec(folder, name: str, audit: str):
    from conftest import write_spec

    return write_spec(folder, study=name, methods="[pg]", seeds="[0]", budgets="[512]", extra=f"audit: {audit}\n")


def clip_setting(path) -> str:
    return "{encoder: clip, clip_checkpoint: " + json.dumps(str(path)) + "}"  # a YAML double-quoted string


def validate(spec, *, in_process: bool = True):
    """`pgsim validate SPEC` with no $PGSIM_CLIP_CHECKPOINT: in process (typer's runner; each subprocess costs ~5 s
    of torch and open_clip imports), or once as a real process, which shows the exit code and stderr a shell sees.
    Both give (returncode, stderr)."""
    if in_process:
        from typer.testing import CliRunner

        from pgsim.orchestrator.cli import app

        saved = os.environ.pop("PGSIM_CLIP_CHECKPOINT", None)
        try:
            result = CliRunner().invoke(app, ["validate", str(spec)])
        finally:
            if saved is not None:
                os.environ["PGSIM_CLIP_CHECKPOINT"] = saved
        return result.exit_code, result.stderr
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    env.pop("PGSIM_CLIP_CHECKPOINT", None)
    out = subprocess.run(PGSIM + ["validate", str(spec)], capture_output=True, text=True, timeout=180, env=env)
    return out.returncode, out.stderr


def test_bad_encoder_settings_stop_validate_in_one_line(tmp_path, awkward_dir, vit_b_16):
    torch.save({key: vit_b_16[key] for key in ("visual.class_embedding", "visual.positional_embedding")},
               awkward_dir / "vit-b-16.pt")  # the first tensors of a ViT-B-16 checkpoint (16-pixel patches)
    (awkward_dir / "notes.pt").write_text("not weights")
    cases = {
        "vit-b-16.pt": ["vit-b-16.pt", "not open_clip ViT-B-32 weights",
                        "visual.positional_embedding has shape (197, 768)", "(50, 768)"],
        "notes.pt": ["notes.pt", "not a state dict", "torch.jit.load(FILE"],
        "nowhere.pt": ["no file at", "nowhere.pt", "PGSIM_CLIP_CHECKPOINT"],
    }
    for index, (file, expected) in enumerate(cases.items()):
        code, stderr = validate(write_audit_spec(tmp_path, f"clip{index}", clip_setting(awkward_dir / file)),
                                in_process=index > 0)
        lines = stderr.strip().splitlines()
        assert code == 2 and len(lines) == 1 and "Traceback" not in stderr, (file, stderr)
        assert "audit.clip_checkpoint" in lines[0] and all(text in lines[0] for text in expected), lines[0]
    code, stderr = validate(write_audit_spec(tmp_path, "unknown", "{encoder: frame_diff, compare: [resnet50]}"))
    assert code == 2 and len(stderr.strip().splitlines()) == 1, stderr
    assert "audit.compare" in stderr and "unknown encoder 'resnet50'" in stderr
    assert "frame_diff" in stderr and "efficientnet_lite0" in stderr  # the names that exist
    code, stderr = validate(write_audit_spec(tmp_path, "meshes", "{encoder: frame_diff, meshes: low-poly}"))
    assert code == 2 and len(stderr.strip().splitlines()) == 1, stderr
    assert "audit.meshes" in stderr and "'light'" in stderr and "'full'" in stderr, stderr
