from pathlib import Path

from common import resources
from common.resources import ENV_HOME, project_dir

ROOT = Path(__file__).resolve().parents[2]


def test_the_checkout_folders_are_found_from_the_source_tree(monkeypatch, tmp_path):
    monkeypatch.delenv(ENV_HOME, raising=False)
    monkeypatch.chdir(tmp_path)  # not from the working directory
    assert project_dir("bags") == ROOT / "bags"
    assert (project_dir("deploy") / "tls" / "robot.json5").is_file()


def test_sightline_home_wins_and_the_working_directory_is_the_last_resort(monkeypatch, tmp_path):
    (tmp_path / "site" / "deploy").mkdir(parents=True)
    monkeypatch.setenv(ENV_HOME, str(tmp_path / "site"))
    assert project_dir("deploy") == tmp_path / "site" / "deploy"
    # no such folder anywhere (an installed wheel, run elsewhere): the working directory's path,
    # so the file-not-found error that follows names a path the user can create
    monkeypatch.setattr(resources, "_SOURCE_TREE", tmp_path / "wheel")
    monkeypatch.chdir(tmp_path)
    assert project_dir("bags") == tmp_path / "bags"
    assert resources.candidates("bags") == [tmp_path / "site" / "bags", tmp_path / "bags"]
