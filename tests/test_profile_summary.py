"""benchmarks/profile_summary.py on a py-spy raw profile whose shares are known (counted by hand below)."""
import json
import subprocess
import sys

from stages import ROOT


def test_the_phase_shares_of_a_known_profile(tmp_path):
    root = str(ROOT)
    lines = [  # 10 samples: 6 in the teacher's training steps (2 of them in backward), 3 in a DAgger worker
        f"<module> ({root}/train_teacher.py:300);train_steps ({root}/train_teacher.py:270) 4",
        f"<module> ({root}/train_teacher.py:300);train_steps ({root}/train_teacher.py:275);"
        "_engine_run_backward (/x/site-packages/torch/autograd/graph.py:800) 2",
        f"spawn_main;_job ({root}/common/dagger.py:90);World.render ({root}/common/world.py:215) 1",
        f"spawn_main;_job ({root}/common/dagger.py:90);dagger_rollout ({root}/common/dagger.py:60) 2",
        " 1",  # a sample py-spy could not read: counted, no function
    ]
    profile = tmp_path / "profile.txt"
    profile.write_text("\n".join(lines) + "\n")
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "profile_summary.py"), str(profile), "--top", "2"],
                         capture_output=True, text=True, check=True)
    summary = json.loads(out.stdout)
    assert summary["samples"] == 10
    assert summary["phases"] == {"training steps (teacher)": 0.6, "backward passes": 0.2, "DAgger rollouts": 0.3,
                                 "rendering": 0.1}
    assert summary["self"] == {"train_teacher.py:train_steps": 0.4, "torch/autograd/graph.py:_engine_run_backward": 0.2}
