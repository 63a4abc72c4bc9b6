"""The command line each tutorial is executed with when the docs are built (its test's).

Named in ``conf.py`` by its import path, so Sphinx can cache the configuration.
"""

import os
from pathlib import Path

SMALL_SETTINGS = {
    "collect_population.py": ["--env", "reacher", "--num-policies", "50"],
    "occupancy_kl_custom_loop.py": ["--iterations", "30"],
    "own_env_tutorial.py": [
        "--tiny",
        "--out-dir",
        str(Path(__file__).resolve().parent / "_build" / "tutorial_outputs"),
    ],
}


def tutorial_argv(gallery_conf: dict, script_vars: dict) -> list[str]:
    """Sphinx-gallery's ``reset_argv``: the tutorial's small settings."""
    return SMALL_SETTINGS.get(os.path.basename(script_vars["src_file"]), [])
