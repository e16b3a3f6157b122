"""Every reported metric against an independent computation on data where the answer is known: the
action error of a constant policy, the probe's R^2 on features that are (or are not) a linear
function of the target, the alignment top-1 on embeddings built to match or not, and the smallest
detectable effect as the effect detected with 80% power when simulated."""
import numpy as np
import pytest
import torch

from common import stats
from common.embeddings import alignment_scores
from common.probe import linear_probe
from common.student import StudentPolicy
from common.student_data import action_error, make_batch


def constant_student(value: torch.Tensor) -> StudentPolicy:
    """A student whose action is `value` whatever it sees: its last layer's weights zero, its bias set so
    the squashed output is `value`."""
    torch.manual_seed(0)
    model = StudentPolicy("rgb", "single", "small_cnn", 16, 8, 8, 3)
    last = [m for m in model.action_mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.atanh(value))  # the action MLP ends in tanh (actions in [-1, 1])
    return model


def test_action_error_of_a_constant_policy_is_its_mean_squared_distance_to_the_labels():
    rng = np.random.default_rng(0)
    n = 37
    tuples = {"frames": rng.integers(0, 256, (n, 1, 1, 32, 64, 3), dtype=np.uint8), "goal": rng.normal(size=(n, 2)),
              "action": rng.uniform(-1, 1, (n, 3)).astype(np.float32), "episode_start": np.repeat([0, 20], [20, 17]),
              "z_teacher": None}
    value = torch.tensor([0.3, -0.5, 0.1])
    model = constant_student(value)
    frames = torch.zeros(1, 3, 3, 32, 64)
    assert torch.allclose(model(frames, torch.zeros(1, 3, 2))[0][0], value, atol=1e-6)  # constant, as built
    expected = float(((tuples["action"] - value.numpy()) ** 2).mean())  # over tuples and the 3 action components
    assert action_error(model, tuples, 3, 6.0, batch_size=8) == pytest.approx(expected, rel=1e-5)


def test_the_action_error_embedding_each_frame_once_equals_the_windowed_forward():
    """The AE embeds every stored frame once and runs the head over each window of them: against the student's
    own forward over every window's frames (what training runs), on random frames, goals and labels, three
    episodes, a window longer than the first episode, and in train mode before (the AE leaves the mode as it was)."""
    rng = np.random.default_rng(3)
    n, window = 29, 4
    tuples = {"frames": rng.integers(0, 256, (n, 1, 1, 32, 64, 3), dtype=np.uint8), "goal": rng.normal(size=(n, 2)),
              "action": rng.uniform(-1, 1, (n, 3)).astype(np.float32), "z_teacher": None,
              "episode_start": np.repeat([0, 3, 15], [3, 12, 14])}
    torch.manual_seed(3)
    model = StudentPolicy("rgb", "single", "small_cnn", 16, 8, 8, window)
    with torch.no_grad():
        model.eval()
        frames, goals, action, _ = make_batch(tuples, np.arange(n), window, "rgb", 6.0)
        expected = float(((model(frames, goals)[0] - action) ** 2).mean())
    model.train()
    assert action_error(model, tuples, window, 6.0, batch_size=7) == pytest.approx(expected, rel=1e-5)
    assert model.training


def test_probe_r2_is_one_for_a_linear_function_and_about_zero_for_noise():
    rng = np.random.default_rng(1)
    n_train, n_test, dim = 400, 200, 24
    target = rng.normal(size=(n_train + n_test, 7))
    mixing = rng.normal(size=(7, dim))
    exact = target @ mixing  # features that are an exact linear function of the target
    noise = rng.normal(size=(n_train + n_test, dim))  # features that know nothing
    groups = np.arange(n_train) // 10  # "episodes" of 10 tuples
    linear = linear_probe(exact[:n_train], target[:n_train], groups, exact[n_train:], target[n_train:])
    assert linear["r2_mean"] > 0.99 and min(linear["r2"].values()) > 0.99
    none = linear_probe(noise[:n_train], target[:n_train], groups, noise[n_train:], target[n_train:])
    assert -0.1 < none["r2_mean"] < 0.05


def test_alignment_top1_is_one_when_embeddings_match_and_chance_when_they_do_not():
    torch.manual_seed(0)
    z1 = torch.randn(320, 32)
    groups = [np.arange(k * 32, (k + 1) * 32) for k in range(10)]
    matched = alignment_scores(z1, 3 * z1 + 0.01 * torch.randn(320, 32), groups)
    assert matched["top1"] == 1.0 and matched["cosine"] > 0.99 and matched["chance"] == 1 / 32
    unrelated = alignment_scores(z1, torch.randn(320, 32), groups)
    assert unrelated["top1"] < 0.15 and abs(unrelated["cosine"]) < 0.05  # chance is 1/32
    shuffled = alignment_scores(z1, z1[torch.randperm(320)], groups)  # right vectors, wrong rows
    assert shuffled["top1"] < 0.15


def test_the_smallest_detectable_effect_is_detected_about_80_percent_of_the_time():
    """Simulated paired success data with a true effect equal to the design's MDE (seeds x layouts): the
    95% interval excludes zero in about 80% of the replications (the MDE's definition), and an effect of
    zero is 'detected' in about 5%."""
    rng = np.random.default_rng(2)
    seeds, layouts, base = 3, 120, 0.5

    def replicate(effect: float) -> bool:
        a = rng.random((seeds, layouts)) < base + effect / 2
        b = rng.random((seeds, layouts)) < base - effect / 2
        e = stats.paired_effect(a.astype(float) - b.astype(float), draws=400, seed=int(rng.integers(1 << 30)))
        return e["ci95"][0] > 0 or e["ci95"][1] < 0

    probe = stats.paired_effect((rng.random((seeds, layouts)) < base).astype(float)
                                - (rng.random((seeds, layouts)) < base).astype(float), draws=400)
    mde = probe["min_detectable_effect_pts"] / 100
    power = np.mean([replicate(mde) for _ in range(150)])
    false_alarm = np.mean([replicate(0.0) for _ in range(150)])
    assert 0.65 <= power <= 0.92, power  # 80% nominal; 150 replications give about +-3 points of noise
    assert false_alarm <= 0.12, false_alarm
