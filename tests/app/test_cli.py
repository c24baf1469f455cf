"""The service's command line: a bad setting is one line naming the variable, not a traceback."""

import os
import subprocess
import sys


def test_a_bad_setting_names_its_environment_variable(tmp_path):
    env = {**os.environ, "ATDN_DATA_DIR": str(tmp_path), "ATDN_CAMERA_HEIGHT_M": "-1"}
    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", "--port", "1"], env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 1
    assert "ATDN_CAMERA_HEIGHT_M='-1': Input should be greater than 0" in r.stderr
    assert "Traceback" not in r.stderr
    assert not list(tmp_path.iterdir())  # nothing half-made: no database file, no index folder
