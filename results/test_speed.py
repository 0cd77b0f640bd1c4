"""results/speed.py --epoch: one timed epoch per env, each at its own preset's schedule."""
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def test_an_epoch_benchmark_times_each_env_at_its_own_presets_schedule_and_refuses_a_bad_flag_in_one_line():
    # The default --env is FetchPush, which has no laptop schedule: the benchmark must not refuse a
    # PointMaze benchmark for it, and must time PointMaze at PointMaze's schedule (the flags given aside).
    speed = os.path.join(HERE, "speed.py")
    done = subprocess.run([sys.executable, speed, "--epoch", "PointMaze_UMaze-v3", "--threads", "1", "--",
                           "--preset", "laptop", "--cycles", "2", "--updates", "2", "--hidden", "32",
                           "--precision", "fp32"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert "laptop preset" in lines[0] and "bf16 products:" in lines[0]
    row = next(line for line in lines if line.startswith("PointMaze_UMaze-v3"))
    assert "fp32" in row and "2 cycles x 2 episodes x 2 updates of 256, 20 eval episodes" in row
    bad = subprocess.run([sys.executable, speed, "--epoch", "PointMaze_UMaze-v3", "--", "--hops", "0"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 1 and bad.stderr.strip() == "speed.py: error: --hops must be at least 1, got 0"
