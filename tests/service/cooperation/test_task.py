"""Task files: TOML and YAML read; bad values refused with the field and the allowed range named."""

import pytest

from models.errors import ConfigError
from service.cooperation.task import TaskConfig, builtin_task, load_task, task_from_dict
from solvers.priority import Priority


def test_toml_and_yaml_task_files_load(tmp_path):
    toml = tmp_path / "t.toml"
    toml.write_text('name = "small"\ninternal_force = 5.0\n[path]\nkind = "rectangle"\nwidth = 0.1\nheight = 0.05\n')
    task = load_task(toml)
    assert task.name == "small" and task.internal_force == 5.0 and task.path.width == 0.1
    yaml_file = tmp_path / "t.yaml"
    yaml_file.write_text("name: wp\npath:\n  kind: waypoints\n  points: [[1.0, 0.05, 0.0], [2.0, 0.0, 0.0]]\n")
    assert load_task(yaml_file).path.points[0] == (1.0, 0.05, 0.0)


@pytest.mark.parametrize(
    "raw, words",
    [
        ({"internal_force": 500.0}, ["internal_force", "less than or equal to 100"]),
        ({"path": {"kind": "rectangle", "width": -0.1}}, ["path.rectangle.width", "greater than 0"]),
        ({"path": {"kind": "rectangle", "peak_speed": 2.0}}, ["peak_speed", "less than or equal to 0.5"]),
        ({"selection": [1, 1, 2, 1, 1, 1]}, ["selection", "0 (force) or 1 (position)"]),
        ({"impedance": {"mass": [0, 1, 1, 1, 1, 1]}}, ["impedance.mass", "(0, 1e4]"]),
        ({"priority": "fastest"}, ["priority", "hic_first"]),
        ({"environment": "contact"}, ["needs a wall"]),
        ({"mode": "contact"}, ["needs a wall"]),
        ({"environment": "nearby"}, ["environment", "'free' or 'contact'"]),
        ({"gains": {"internal_ki": 5000}}, ["gains.internal_ki", "less than or equal to 1500"]),
        ({"colour": "red"}, ["colour", "Extra inputs are not permitted"]),
        ({"name": "../../../../elsewhere/x"}, ["name", "it names the run folder"]),
        ({"name": "a\x00b"}, ["name", "letters, digits"]),
        ({"name": "x" * 5000}, ["name", "(5002 characters)"]),
        ({"path": {"kind": "waypoints", "points": [[1e9, 0.0, 0.0]]}}, ["waypoint's time", "at most 600 s"]),
        ({"env_force": [float("nan"), 0, 0, 0, 0, 0]}, ["env_force.0", "finite number"]),
        ({"env_force": [0, 0, 1e6, 0, 0, 0]}, ["env_force", "+-200 N"]),
        ({"internal_force": float("inf")}, ["internal_force", "finite number"]),
    ],
)
def test_bad_task_is_refused_naming_field_and_range(raw, words):
    with pytest.raises(ConfigError) as info:
        task_from_dict(raw, "bad.toml")
    text = str(info.value)
    assert text.startswith("bad.toml: ")
    for w in words:
        assert w in text, text


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_task(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_task(bad)
    other = tmp_path / "task.ini"
    other.write_text("{}")
    with pytest.raises(ConfigError, match="must end in .toml, .yaml, .yml or .json"):
        load_task(other)


def test_builtin_tasks():
    assert builtin_task("rectangle") == TaskConfig()
    wall = builtin_task("wall")
    assert wall.environment == "contact" and wall.selection[2] == 0 and wall.env_force[2] == 10.0
    assert builtin_task("frictional").priority is Priority.SWITCHED
    with pytest.raises(ConfigError, match="unknown task"):
        builtin_task("circle")


def test_a_task_file_of_the_old_spelling_loads(tmp_path):
    """`mode = "contact"` (the field's old name) still reads as environment; a task saved today reads back."""
    wall = builtin_task("wall")
    old = tmp_path / "old.toml"
    old.write_text('name = "wall"\nmode = "contact"\nselection = [1, 1, 0, 1, 1, 1]\nenv_force = [0, 0, 10, 0, 0, 0]\n'
                   '[path]\nkind = "waypoints"\npoints = [[2.0, 0.08, 0.0], [6.0, -0.08, 0.0], [8.0, 0.0, 0.0]]\n'
                   '[wall]\nnormal = [0, 0, 1]\npoint = [0, 0, 0.355]\nstiffness = 5000.0\ndamping = 50.0\n'
                   'friction = 0.0\n')
    assert load_task(old) == wall
    saved = tmp_path / "saved.json"
    saved.write_text(wall.model_dump_json())
    assert '"environment":"contact"' in saved.read_text() and load_task(saved) == wall
    assert task_from_dict({"priority": "weighted"}).priority is Priority.WEIGHTED


@pytest.mark.parametrize("name, text", [
    ("bin.toml", b"\x80\x81binary"),
    ("list.yaml", b"- 1\n- 2\n"),
    ("scalar.yaml", b"just words\n"),
    ("list.json", b"[1, 2]"),
    ("nul.toml", b'name = "a\x00"'),
])
def test_a_file_that_is_no_task_is_refused_in_one_line(tmp_path, name, text):
    """Binary files, and files whose top level is not a mapping: one line naming the file, no traceback."""
    path = tmp_path / name
    path.write_bytes(text)
    with pytest.raises(ConfigError) as info:
        load_task(path)
    message = str(info.value)
    assert message.startswith(str(path)) and "\n" not in message, message
