"""The example scripts run as a user would run them."""

import re


def test_collect_population_summarises_every_task(run_python):
    stdout = run_python(
        "examples/collect_population.py", "--env", "reacher", "--num-policies", "50"
    )
    assert "stored 50 trajectories" in stdout
    for task in ("speed", "clockwise", "c-clockwise", "radial"):
        assert re.search(rf"^{task}\s", stdout, re.M), stdout


def test_occupancy_kl_custom_loop_beats_the_untrained_autoencoder(run_python):
    stdout = run_python("examples/occupancy_kl_custom_loop.py", "--iterations", "30")
    match = re.search(r"KL fwd .*: ([\d.e+-]+) untrained, ([\d.e+-]+) after", stdout)
    assert match, stdout
    before, after = map(float, match.groups())
    assert after < before - 0.5, stdout
    assert "mean action error" in stdout and "log-std at bound" in stdout
