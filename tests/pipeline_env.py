"""Helpers for tests that run the real `tasks` DAG with the `luigi` command line in a temp dir."""
import contextlib
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"

TINY_WORLD = """
[BuildWorld]
n_train_houses = 1
n_unseen_houses = 1
n_test_houses = 1
rooms_per_house = [3, 3]
viewpoints_per_house = [8, 10]
train_paths_per_house = 12
val_seen_paths_per_house = 4
val_unseen_paths_per_house = 6
test_paths_per_house = 6

[RenderViews]
width = 32
height = 24
"""


def write_cfg(tmp: Path, extra: str = "") -> Path:
    """The repository's luigi.cfg with the artifact root in ``tmp``, overridden by ``extra``."""
    import configparser

    cp = configparser.ConfigParser(interpolation=None)
    cp.optionxform = str
    cp.read_string((REPO / "luigi.cfg").read_text())
    cp.set("dataset", "root", str(tmp / "artifacts"))
    cp.set("dataset", "data_dir", str(DATA))
    over = configparser.ConfigParser(interpolation=None)
    over.optionxform = str
    over.read_string(extra)
    for sec in over.sections():
        if not cp.has_section(sec):
            cp.add_section(sec)
        for k, v in over.items(sec):
            cp.set(sec, k, v)
    cfg = tmp / "luigi.cfg"
    with open(cfg, "w") as f:
        cp.write(f)
    return cfg


def luigi_cmd(tmp: Path, *args: str, local: bool = True, check: bool = True, timeout: int = 600,
              profile: str | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("LUIGI_CONFIG_PATH", None)
    if profile:
        env["LUIGI_CONFIG_PATH"] = profile
    cmd = [sys.executable, "-m", "luigi", "--module", "tasks", *args] + (["--local-scheduler"] if local else [])
    p = subprocess.run(cmd, cwd=cwd or tmp, env=env, capture_output=True, text=True, timeout=timeout)
    if check:
        assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-6000:]
    return p


@contextlib.contextmanager
def luigi_config(path: Path | None):
    """luigi's configuration with one more file read last (in this process); restored afterwards."""
    from luigi.configuration import get_config
    from luigi.task_register import Register

    cls = type(get_config())
    saved_paths, saved = list(cls._config_paths), cls._instance
    cls._config_paths = saved_paths + ([str(path)] if path else [])
    cls._instance = None
    Register.clear_instance_cache()  # task instances cache fingerprints and paths of the config they saw
    try:
        yield get_config()
    finally:
        cls._config_paths, cls._instance = saved_paths, saved
        Register.clear_instance_cache()
