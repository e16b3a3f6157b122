"""What each evaluated policy is, for the tables: its row label (how it sees, how it was trained), the
published method it stands for (Table IV) and the paper's row beside it (Tables II and III), read from
its self-describing checkpoint after checking it was trained on the world evaluated.
"""
from __future__ import annotations

from pathlib import Path

from common.checkpoint import check_trained_on, load_checkpoint
from common.cli import user_error, user_errors
from common.encoders import starts_from_imagenet
from common.teacher import teacher_goal_history

CHECKED_FIELDS = ("image_width", "image_height", "num_cameras", "camera")  # a policy must match the world in these
# The paper's ResNet-18 rows (Tables II and III) that correspond to ours by modality, view, KD and
# whether the encoder is trained ("finetuned"). The paper's RGB baselines are frozen ImageNet
# encoders: only a frozen student started from --pretrained ImageNet weights corresponds to them.
PAPER_ROWS = {
    ("rgb", "single", "none", "frozen-imagenet"): {
        "method": "Resnet18 RGB single (frozen)", "ae_train": 0.0051, "ae_test": 0.0734, "nav_ae": 0.0739,
        "sr": 31.0, "md": "4.08 ± 0.34", "time": "16.51 (26.64)"},
    ("rgb", "omni", "none", "frozen-imagenet"): {
        "method": "Resnet18 RGB omni (frozen)", "ae_train": 0.0038, "ae_test": 0.0226, "nav_ae": 0.0479,
        "sr": 40.0, "md": "5.19 ± 0.42", "time": "21.36 (29.54)"},
    ("depth", "single", "none", "trained"): {
        "method": "Resnet18 depth single", "ae_train": 0.0020, "ae_test": 0.0050, "nav_ae": 0.0050, "sr": 69.0,
        "md": "8.28 ± 0.33", "time": "10.15 (17.62)"},
    ("depth", "omni", "none", "trained"): {
        "method": "Resnet18 depth omni", "ae_train": 0.0012, "ae_test": 0.0037, "nav_ae": 0.0037, "sr": 74.0,
        "md": "8.94 ± 0.31", "time": "12.20 (19.90)"},
    ("rgb", "single", "infonce", "trained"): {
        "method": "Ours-Rnet18", "ae_train": 0.0030, "ae_test": 0.0070, "nav_ae": 0.0070, "sr": 67.0,
        "md": "8.08 ± 0.21", "time": "16.85 (26.61)"},
}
PUBLISHED_METHODS = {  # train_student.py --method: the rows of the paper's Table IV, on our data and protocol
    "robosaga": "RoboSaGA (RGB single, saliency-guided augmentation)",
    "visarl": "ViSaRL (RGB single, predicted saliency as a fourth channel)",
    "cl4nav": "CL4Nav (RGB single, RGB-depth contrastive encoder, frozen)",
}


def student_method(modality: str, view: str, kd: str, encoder: str, encoder_training: str, augment: str,
                   imagenet: bool = False) -> str:
    """The row label of a student: what it sees, how it was trained (EfficientNet-Lite0 named, so that
    its rows stand beside the small CNN's or the ResNet's)."""
    if encoder == "none":
        return "blind (goal history only)"
    what = f"{modality.upper() if modality == 'rgb' else modality} {view}"
    if (modality, view, kd, encoder_training) == ("rgb", "single", "infonce", "trained"):
        label = "ours"
    elif kd == "infonce":
        label = f"{what}, InfoNCE to the teacher"
    else:
        label = f"{what}, imitation only"
    if encoder_training != "trained":
        label += ", encoder frozen at " + ("ImageNet weights" if encoder_training == "frozen-imagenet" else "random init")
    if encoder == "efficientnet-lite0":
        label += " (EfficientNet-Lite0" + ("" if encoder_training != "trained" else ", from ImageNet" if imagenet
                                           else ", from scratch") + ")"
    return label if augment == "none" else f"{label}, {augment} jitter"


def describe_policy(name: str, path: Path, expert_kind: str, dataset_fields: dict, meta_path: Path) -> dict:
    """What a policy is (for the tables), after checking it was trained on this world's images."""
    if name == "expert":
        return {"kind": "expert", "method": f"expert ({expert_kind}, state)", "modality": "state", "view": "-", "kd": "-",
                "encoder": "-", "ae_train": 0.0, "ae_test": 0.0, "parameters": None, "paper_row": None}
    with user_errors():  # missing, truncated or trained on other images: one line naming the file
        ckpt = load_checkpoint(path, name, "train_teacher.py" if name == "teacher" else "train_student.py")
        check_trained_on(ckpt["dataset"], dataset_fields, CHECKED_FIELDS, str(path), f"the world evaluated here ({meta_path})")
    margs, metrics = ckpt["model_args"], ckpt["metrics"]
    params = sum(v.numel() for k, v in ckpt["model"].items() if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    enc_params = sum(v.numel() for k, v in ckpt["model"].items()
                     if k.startswith("encoder.") and not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    if name == "teacher":
        try:
            history = teacher_goal_history(ckpt, path)
        except ValueError as exc:
            user_error(str(exc))
        rounds = ckpt["args"].get("dagger_rounds", 0)
        recipe = "the paper's: one goal, no DAgger" if (history, rounds) == (1, 0) else \
            f"last {history} goals, {rounds} DAgger rounds"
        return {"kind": "teacher", "method": f"omni-depth teacher ({margs['encoder']}, no LSTM; {recipe})",
                "modality": "depth", "view": "omni", "kd": "-", "encoder": margs["encoder"], "goal_history": history,
                "dagger_rounds": rounds, "ae_train": metrics["ae_train"], "ae_test": metrics["ae_test"],
                "validation": metrics.get("validation"), "probe": metrics.get("probe"), "parameters": params,
                "encoder_parameters": enc_params, "paper_row": None}
    a = ckpt["args"]
    kd, augment = a["kd"], a.get("augment", "none")
    imagenet = starts_from_imagenet(margs["encoder"], a.get("pretrained"))
    encoder_training = "trained" if not a.get("freeze_encoder") else "frozen-imagenet" if imagenet else "frozen-random"
    published = a.get("method", "none")  # a published alternative to distillation (Table IV), or none
    row = PAPER_ROWS.get((margs["modality"], margs["view"], kd, encoder_training)) if augment == "none" and \
        margs["encoder"] != "none" and published == "none" else None
    label = student_method(margs["modality"], margs["view"], kd, margs["encoder"], encoder_training, augment, imagenet)
    return {"kind": "student", "method": PUBLISHED_METHODS.get(published, label), "published_method": published,
            "modality": margs["modality"] if margs["encoder"] != "none" else "-", "view": margs["view"]
            if margs["encoder"] != "none" else "-", "kd": kd, "augment": augment, "encoder_training": encoder_training,
            "encoder": margs["encoder"], "window": margs.get("window", 5),
            "memory": margs.get("memory", "window"), "ae_train": metrics["ae_train"],
            "ae_test": metrics["ae_test"], "parameters": params, "encoder_parameters": enc_params, "paper_row": row}
