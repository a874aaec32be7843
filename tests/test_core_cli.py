"""Core: the offline ``simulate`` command line (no ROS)."""
import csv

import numpy as np
import pytest

from tank_bringup_scripts import simulate
from tank_bringup_scripts.scenario import paper_scenario
from tank_plant.model import load_tank_parameters

HEADER = 't_s,reference_m,level_m,level_estimate_m,disturbance_estimate_m3s,inlet_flow_m3s,solve_time_s'
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
PARAMS, SCENARIO = load_tank_parameters(), paper_scenario()


def read_rows(path):
    with open(path, newline='') as handle:
        return [[float(v) for v in row] for row in list(csv.reader(handle))[1:]]


def test_csv(tmp_path, capsys):
    path = tmp_path / 'out.csv'
    assert simulate.main(['--mode', 'lmpc', '--csv', str(path), '--duration', '40']) == 0
    lines = path.read_text().splitlines()
    assert lines[0] == HEADER
    rows = np.array(read_rows(path))
    samples = round(40 / PARAMS.T_s)
    assert rows.shape == (samples, 7)
    assert np.array_equal(rows[:, 0], np.arange(samples) * PARAMS.T_s)  # t = k*T_s
    assert np.array_equal(rows[:, 1], [SCENARIO.reference.value(t) for t in rows[:, 0]])  # the paper's reference
    assert rows[0, 2] == SCENARIO.initial_level
    assert np.all((rows[:, 5] >= PARAMS.q_min) & (rows[:, 5] <= PARAMS.q_max))
    assert np.all(rows[:, 6] >= 0.0)
    assert 'IAE' in capsys.readouterr().out  # the metrics table


def colour_mask(picture, rgb, tolerance=0.02):
    """Where the picture has colour ``rgb`` (the core of a line drawn in it)."""
    return np.all(np.abs(picture[:, :, :3] - np.array(rgb)) < tolerance, axis=2)


def test_png(tmp_path):
    """The figure holds its curves (100 s of the paper's scenario: the reference steps up at
    50 s). In the upper axes the NMPC's level, in its colour across more than half of the figure's width, rising
    over the middle of it (where no legend is), and the reference's black vertical step; in the
    lower axes the NMPC's inlet flow, as wide (the dotted bound drawn over it hides some), rising to the bound."""
    from matplotlib import colors, image

    path = tmp_path / 'figure.png'
    assert simulate.main(['--mode', 'nmpc', '--png', str(path), '--duration', '100']) == 0
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    picture = image.imread(path)
    assert picture.shape[:2] == (720, 960), picture.shape  # 8 x 6 inches at 120 dpi
    width = picture.shape[1]
    middle = slice(int(0.35 * width), int(0.75 * width))  # t of about 35..80 s: no legend, no frame
    blue = colour_mask(picture, colors.to_rgb('tab:blue'))
    for name, rows in (('level', slice(0, 360)), ('inlet flow', slice(360, 720))):
        curve = blue[rows]
        covered = int(curve.any(axis=0).sum())
        assert covered > 0.5 * width, f'{name}: {covered} of {width} columns hold the NMPC colour'
        heights = np.nonzero(curve[:, middle].any(axis=1))[0]
        assert heights.size and heights.max() - heights.min() > 100, f'{name}: no rise in the middle: {heights}'
    upper = picture[:360, middle, :3]
    dark_grey = (upper.max(axis=2) < 0.4) & (np.ptp(upper, axis=2) < 0.05)  # the thin black line, antialiased
    step = int(dark_grey.sum(axis=0).max())
    assert step > 100, f'reference: its longest black column in the middle is {step} px'


def test_scenario_overrides(tmp_path):
    path = tmp_path / 'out.csv'
    argv = ['--mode', 'nmpc', '--csv', str(path), '--duration', '60', '--step-times', '20',
            '--levels', '0.4', '0.6', '--disturbance', '0.002', '--horizon', '8', '--q-u', '50']
    assert simulate.main(argv) == 0
    rows = np.array(read_rows(path))
    assert rows.shape == (round(60 / PARAMS.T_s), 7)
    assert np.array_equal(rows[:, 1], np.where(rows[:, 0] >= 20.0, 0.6, 0.4))


def test_params_file_override(tmp_path):
    override = tmp_path / 'override.yaml'
    override.write_text('/**:\n  ros__parameters:\n    sample_time: 1.0\n    scenario:\n      duration: 10.0\n')
    path = tmp_path / 'out.csv'
    assert simulate.main(['--mode', 'lmpc', '--csv', str(path), '--params-file', str(override)]) == 0
    rows = np.array(read_rows(path))
    assert np.array_equal(rows[:, 0], np.arange(10) * 1.0)


@pytest.mark.parametrize('argv', [
    ['--step-times', '20', '--levels', '0.4'],  # one level too few
    ['--initial-level', '2.5'],
    ['--mode', 'pid'],
    ['--horizon', '0'],
])
def test_bad_arguments_exit_with_usage_error(tmp_path, argv, capsys):
    with pytest.raises(SystemExit) as info:
        simulate.main(['--csv', str(tmp_path / 'x.csv'), '--duration', '4', *argv])
    assert info.value.code == 2
    assert 'error' in capsys.readouterr().err
    assert not (tmp_path / 'x.csv').exists()


def test_executor_option_outside_ros_args():
    """``--executor single|events`` before ``--ros-args`` picks the process's executor (the run
    script's lockstep gives ``events``); default the SingleThreadedExecutor; a bad name exits 2."""
    from rclpy.executors import SingleThreadedExecutor

    from tank_plant.ros.runner import EXECUTORS, executor_option

    assert executor_option(["controller", "--executor", "events", "--ros-args", "-r", "__ns:=/t"]) is EXECUTORS["events"]
    assert executor_option(["controller", "--ros-args", "-p", "executor:=events"]) is SingleThreadedExecutor
    assert executor_option(["controller"]) is SingleThreadedExecutor
    with pytest.raises(SystemExit) as exc:
        executor_option(["controller", "--executor", "fastest"])
    assert exc.value.code == 2
