"""The four packages as the ROS tools read them: each package.xml as catkin_pkg parses it (colcon-ros,
rosdep and ``ros2 pkg`` use catkin_pkg), colcon's package discovery and dependency graph, and the
install files for a full ROS 2 Jazzy install (requirements-ros.txt, the README's rosdep command).
The colcon build itself and a fresh shell on its install: tests/test_ros_colcon_run.py."""
from __future__ import annotations

import ast
import logging
import re
import subprocess
import sys
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from catkin_pkg.package import parse_package

from support.processes import PACKAGES, REPO

#: Third-party modules the packages import, and the package.xml dependency (rosdep key, or the PyPI
#: name that rosdep must skip) that provides each. Any other non-stdlib import is a ROS package of
#: the same name (rclpy, std_msgs, ament_index_python, ...) or one of the four.
MODULE_DEPENDENCY = {
    "numpy": "python3-numpy", "scipy": "python3-scipy", "yaml": "python3-yaml",
    "matplotlib": "python3-matplotlib", "casadi": "casadi-pip", "osqp": "osqp", "rosbags": "rosbags",
    "mcap": "mcap", "mcap_ros2": "mcap-ros2-support", "psutil": "python3-psutil",
    "dask": "dask", "distributed": "distributed", "pyarrow": "pyarrow", "tqdm": "tqdm",
    "foxglove": "foxglove-sdk",
}

#: Names that requirements-ros.txt must not contain: a ROS stack or ROS tooling from PyPI beside
#: apt's (rclpy and the ros-* wheels, colcon, rosdep, catkin_pkg, ament, rosidl and its empy and
#: lark, pytest), and what apt provides through the rosdep keys python3-numpy, python3-scipy,
#: python3-yaml and python3-matplotlib: a second numpy in the venv would shadow the one apt's
#: scipy was built for.
FORBIDDEN_IN_ROS_REQUIREMENTS = re.compile(
    r"^(ros-.*|rclpy|rcl.*|rmw.*|rosidl.*|ament.*|colcon.*|catkin.*|rosdep.*|rosdistro|rospkg.*|rosinstall.*"
    r"|vcstool|empy|lark|lark-parser|pytest.*|hypothesis|setuptools|wheel|pip"
    r"|numpy|scipy|pyyaml|matplotlib)$")

# -- package.xml -----------------------------------------------------------------------------------

#: REP 149 (package format 3, package_format3.xsd): the children of <package> in this order; all
#: dependency tags may come in any order among themselves.
_FORMAT3_ORDER = ("name", "version", "description", "maintainer", "license", "url", "author", "depends",
                  "group_depend", "member_of_group", "export")
_DEPENDENCY_TAGS = {"build_depend", "build_export_depend", "buildtool_depend", "buildtool_export_depend",
                    "exec_depend", "depend", "doc_depend", "test_depend", "conflict", "replace"}


def _manifest(pkg: str) -> Path:
    return REPO / pkg / "package.xml"


def _parse_quietly(path: Path):
    """catkin_pkg.parse_package, with every way it can warn caught: its warnings list, Python
    warnings, logging, and prints to stderr (it prints a warning when given no list)."""
    found: list[str] = []
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as python_warnings:
            warnings.simplefilter("always")
            package = parse_package(str(path), warnings=found)
    finally:
        root.removeHandler(handler)
    found += [str(w.message) for w in python_warnings]
    found += [r.getMessage() for r in records if r.levelno >= logging.WARNING]
    return package, found


@pytest.mark.parametrize("pkg", PACKAGES)
def test_package_xml_parses_with_catkin_pkg_without_a_warning(pkg, capfd):
    package, found = _parse_quietly(_manifest(pkg))
    out, err = capfd.readouterr()
    assert found == [] and err == "", (found, err)
    assert package.name == pkg and package.package_format == 3
    assert package.get_build_type() == "ament_python"
    assert package.maintainers and all(m.email for m in package.maintainers)
    assert package.licenses == ["Apache-2.0"]
    package.validate(warnings=found)  # what colcon-ros and rosdep call after parsing
    assert found == []


@pytest.mark.parametrize("pkg", PACKAGES)
def test_package_xml_follows_the_format_3_schema(pkg):
    text = _manifest(pkg).read_text()
    assert '<?xml-model href="http://download.ros.org/schema/package_format3.xsd"' in text
    root = ET.fromstring(text)  # well-formed XML (a "--" inside a comment is not)
    assert root.tag == "package" and root.attrib == {"format": "3"}
    tags = [child.tag for child in root]
    ranks = [_FORMAT3_ORDER.index("depends" if tag in _DEPENDENCY_TAGS else tag) for tag in tags]
    assert ranks == sorted(ranks), f"children of <package> out of the schema's order: {tags}"
    for tag in ("name", "version", "description"):
        assert tags.count(tag) == 1, tag
    assert tags.count("export") == 1 and tags.count("maintainer") >= 1 and tags.count("license") >= 1
    assert re.fullmatch(r"[a-z](_?[a-z0-9]+)*", root.findtext("name"))
    assert re.fullmatch(r"(0|[1-9][0-9]*)\.(0|[1-9][0-9]*)\.(0|[1-9][0-9]*)", root.findtext("version"))
    for child in root:
        if child.tag in _DEPENDENCY_TAGS:
            assert child.text and child.text == child.text.strip() and not child.attrib, ET.tostring(child)


def _setup_keywords(pkg: str) -> dict:
    """The literal keyword arguments of the setup() call in pkg/setup.py."""
    tree = ast.parse((REPO / pkg / "setup.py").read_text())
    call = next(n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup")
    return {k.arg: k.value.value for k in call.keywords if isinstance(k.value, ast.Constant)}


@pytest.mark.parametrize("pkg", PACKAGES)
def test_setup_py_says_what_package_xml_says(pkg):
    package, _ = _parse_quietly(_manifest(pkg))
    setup = _setup_keywords(pkg)
    assert (setup["version"], setup["description"], setup["license"]) == (
        package.version, package.description, package.licenses[0])
    assert (setup["maintainer"], setup["maintainer_email"]) == (package.maintainers[0].name,
                                                                package.maintainers[0].email)


def _imported_modules(pkg: str) -> set[str]:
    """Top-level modules imported (absolutely) by the package's own modules."""
    names = set()
    for path in (REPO / pkg / pkg).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names.add(node.module.split(".")[0])
    return {n for n in names if n not in sys.stdlib_module_names and n != pkg}


@pytest.mark.parametrize("pkg", PACKAGES)
def test_package_xml_declares_everything_the_code_imports(pkg):
    package, _ = _parse_quietly(_manifest(pkg))
    declared = {d.name for d in package.exec_depends}
    needed = {MODULE_DEPENDENCY.get(module, module) for module in _imported_modules(pkg)}
    assert needed - declared == set(), f"{pkg}/package.xml lacks exec_depend on {sorted(needed - declared)}"


# -- colcon ------------------------------------------------------------------------------------------

def _colcon(*args: str) -> str:
    proc = subprocess.run([sys.executable, "-m", "colcon", *args, "--base-paths", *PACKAGES], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "WARNING" not in proc.stderr, proc.stderr
    return proc.stdout


def test_colcon_list_reports_four_ament_python_packages_in_build_order():
    rows = [line.split("\t") for line in _colcon("list", "--topological-order").splitlines()]
    assert sorted(rows) == sorted([pkg, pkg, "(ros.ament_python)"] for pkg in PACKAGES)
    order = [row[0] for row in rows]
    assert order[0] == "tank_plant" and order[-1] == "tank_bringup_scripts", order


def test_colcon_graph_has_the_package_dependencies():
    edges = set(re.findall(r'^\s*"(\w+)" -> "(\w+)"', _colcon("graph", "--dot"), re.M))
    assert edges == {("tank_estimator", "tank_plant"), ("tank_mpc", "tank_plant"),
                     ("tank_bringup_scripts", "tank_plant"), ("tank_bringup_scripts", "tank_estimator"),
                     ("tank_bringup_scripts", "tank_mpc")}


# -- a full ROS 2 install: requirements-ros.txt and rosdep -------------------------------------------

def _normalize(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _pins(path: Path) -> dict[str, str]:
    """name -> version of the ``name==version`` lines of a requirements file (others ignored)."""
    pins = {}
    for line in path.read_text().splitlines():
        match = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)(\[[^\]]*\])?==(\S+)", line.split("#")[0].strip())
        if match:
            pins[_normalize(match.group(1))] = match.group(3)
    return pins


def test_requirements_ros_names_only_exact_pins_and_no_ros_stack():
    lines = [line.split("#")[0].strip() for line in (REPO / "requirements-ros.txt").read_text().splitlines()]
    lines = [line for line in lines if line]
    ros_pins = _pins(REPO / "requirements-ros.txt")
    assert lines and len(ros_pins) == len(lines), "every line of requirements-ros.txt must be name==version"
    forbidden = sorted(name for name in ros_pins if FORBIDDEN_IN_ROS_REQUIREMENTS.match(name))
    assert forbidden == [], f"requirements-ros.txt must not name {forbidden}"
    dev_pins = {**_pins(REPO / "constraints.txt"), **_pins(REPO / "requirements.txt")}
    differ = {name: (version, dev_pins.get(name)) for name, version in ros_pins.items() if dev_pins.get(name) != version}
    assert differ == {}, f"pinned otherwise (or not at all) in requirements.txt / constraints.txt: {differ}"


def _readme_rosdep_command() -> str:
    commands = [line for line in (REPO / "README.md").read_text().splitlines() if line.startswith("rosdep install ")]
    assert len(commands) == 1, commands
    return commands[0]


def test_readme_rosdep_skips_exactly_the_dependencies_without_a_rosdep_key():
    """The PyPI-only dependencies are declared in package.xml by their PyPI name and skipped by
    the README's rosdep command; casadi is declared by its rosdep key casadi-pip. Every one of
    them is installed by requirements-ros.txt."""
    command = _readme_rosdep_command()
    assert "--from-paths src" in command and "--ignore-src" in command
    skipped = set(re.search(r'--skip-keys "([^"]*)"', command).group(1).split())
    declared = set()
    for pkg in PACKAGES:
        package, _ = _parse_quietly(_manifest(pkg))
        declared |= {d.name for d in package.exec_depends + package.test_depends}
    ros_pins = _pins(REPO / "requirements-ros.txt")
    pip_only = {name for name in declared if _normalize(name) in ros_pins}
    assert skipped == pip_only
    pip_keys = {name[: -len("-pip")] for name in declared if name.endswith("-pip")}
    assert pip_keys == {"casadi"} and all(_normalize(name) in ros_pins for name in pip_keys)
