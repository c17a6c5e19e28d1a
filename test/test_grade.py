"""`haptic-anatomy grade`: metrics of synthetic sessions against values computed by hand (a
straight tool path at constant speed, a force plateau above a safe threshold for exactly 0.5 s,
particles pressed in by a known depth, a bounce inside the debounce, a touch no particle frame
saw), the fast CDR decoders against rclpy, SPARC against the analytic arc length of a Gaussian,
deterministic JSON, self-contained HTML, the CSV of several files, and bad input (exit status 2,
one line, no traceback)."""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from rclpy.serialization import serialize_message
from scipy.integrate import quad
from std_msgs.msg import String
from support import pose_stamped, wrench_stamped

from haptic_anatomy import cli
from haptic_anatomy.grading import grade
from haptic_anatomy.grading.metrics import (attribute_steps, episodes, sparc, step_durations,
                                            tool_track)
from haptic_anatomy.grading.output import report_json
from haptic_anatomy.grading.rubric import default_rubric_path, load_rubric
from msgs_util.convert import MarkerArrayEncoder, point_cloud
from msgs_util.session import reading
from msgs_util.session.layout import LOSSES_METADATA, SESSION_METADATA
from msgs_util.session.losses import TopicLosses, record as losses_record
from msgs_util.session.qos_yaml import qos_profiles_yaml
from msgs_util.session.recording import SessionWriter
from soft_tissue_sim.building.creation import box_tetmesh
from soft_tissue_sim.building.tetmesh import boundary_triangles
from soft_tissue_sim.errors import InputError

REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000_000_000_000
MS = 1_000_000
INFINITE = (9223372036, 854775807)
QOS = qos_profiles_yaml([{'history': 'keep_last', 'depth': 10, 'reliability': 'reliable',
                          'durability': 'volatile', 'deadline': INFINITE, 'lifespan': INFINITE,
                          'liveliness': 'automatic', 'liveliness_lease_duration': INFINITE,
                          'avoid_ros_namespace_conventions': False}])
ORGANS = ('liver', 'gallbladder', 'kidney')
COLORS = np.array([[0.55, 0.2, 0.15], [0.35, 0.55, 0.2], [0.6, 0.25, 0.3]])
#: organ boxes (extents, centre), m: along x, below the tool's line y = 0.045 m
BOXES = (((0.08, 0.04, 0.04), (0.07, 0.02, 0.0)), ((0.03, 0.03, 0.03), (-0.04, 0.02, 0.0)),
         ((0.04, 0.04, 0.04), (0.14, 0.02, 0.0)))
SPEED = 0.05    # m/s along +x, from x = 0
N_STEPS = 3000  # 3 s at 1 kHz
#: steps in contact: liver 1000-1999 (1 N, 2 N on 1250-1749), a bounce 2010-2029 (1 N, no frame
#: shows it: the liver is nearest the tool), a touch 2530-2549 (0.5 N) nearest the kidney
PLATEAU = range(1250, 1750)
BOUNCE = range(2010, 2030)
TOUCH = range(2530, 2550)
RUBRIC = {'name': 'test rubric', 'contact_debounce_s': 0.05, 'max_duration_s': 2.0,
          'max_peak_force_n': 2.5, 'min_smoothness_sparc': -10.0,
          'organs': {'liver': {'safe_force_n': 1.5, 'max_time_above_safe_s': 0.4,
                               'min_contact_s': 1.0},
                     'kidney': {'safe_force_n': 2.0, 'max_time_above_safe_s': 1.0}}}


def organ_boxes():
    """Rest particles (p, 3), organ ids (p,), boundary triangles (t, 3), organ offsets (4,)."""
    positions, organs, triangles, offsets = [], [], [], [0]
    start = 0
    for o, (extents, centre) in enumerate(BOXES):
        p, tets = box_tetmesh(np.array(extents), 0.01, np.array(centre))
        positions.append(p)
        organs.append(np.full(len(p), o))
        triangles.append(boundary_triangles(tets) + start)
        offsets.append(offsets[-1] + len(triangles[-1]))
        start += len(p)
    return (np.concatenate(positions), np.concatenate(organs), np.concatenate(triangles),
            np.array(offsets))


REST, REST_ORGANS, TRIANGLES, OFFSETS = organ_boxes()


def step_forces(n: int = N_STEPS) -> np.ndarray:
    """(n, 3) N of the known session: the force pushes the tool up (+y)."""
    magnitude = np.zeros(n)
    magnitude[1000:2000] = 1.0
    magnitude[PLATEAU.start:PLATEAU.stop] = 2.0
    magnitude[BOUNCE.start:BOUNCE.stop] = 1.0
    magnitude[TOUCH.start:TOUCH.stop] = 0.5
    return magnitude[:, None] * np.array([0.0, 1.0, 0.0])


def tool_positions(n: int = N_STEPS) -> np.ndarray:
    """(n, 3) m: a straight line along +x at SPEED, 1 kHz."""
    t = np.arange(n) * 1e-3
    return np.stack([SPEED * t, np.full(n, 0.045), np.zeros(n)], axis=1)


def frames(n: int = N_STEPS) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(step, positions, contact) at 10 Hz: the liver particles nearest the tool are held and
    pressed 2 mm in (4 mm at 1.5 s, on the plateau); a gallbladder particle is moved 10 mm
    without contact (no indentation)."""
    out = []
    tool = tool_positions(n)
    liver = np.flatnonzero(REST_ORGANS == 0)
    for k in range(0, n, 100):
        positions, contact = REST.copy(), np.zeros(len(REST), bool)
        if 1000 <= k < 2000:
            held = liver[np.argsort(np.linalg.norm(REST[liver] - tool[k], axis=1))[:4]]
            contact[held] = True
            positions[held, 1] -= 0.004 if k == 1500 else 0.002
        positions[np.flatnonzero(REST_ORGANS == 1)[0], 1] += 0.01
        out.append((k, positions, contact))
    return out


def write_session(path: Path, *, session_id: str = 'known', n: int = N_STEPS,
                  metadata: dict | None = None, topics=None, forces: np.ndarray | None = None,
                  stamps: np.ndarray | None = None, received: np.ndarray | None = None,
                  parameters: dict | None = None, losses: dict | None = None) -> Path:
    """The known session as the recorder writes it (real messages, serialised by rclpy).

    metadata : replaces the session metadata (None: the default of format 1)
    topics : only these topics (None: all). A chunk holds 0.5 s (the rest topics: the first).
    forces : (n, 3) N, instead of the known session's; stamps, received : (n,) int ns, the
    header stamps and receive times of step k and of the tool pose and particle frame sent with
    it (default: 1 kHz from T0, received 0.2 ms later)
    parameters : the simulator's recorded parameters (None: dt 1 ms, physics_rate 1 kHz)
    losses : the recorder's loss record, written at the end (None: none, as an older recorder)
    """
    forces = step_forces(n) if forces is None else forces
    poses = tool_positions(n)
    stamps = T0 + np.arange(n) * MS if stamps is None else stamps
    received = stamps + 200_000 if received is None else received
    clouds = {k: (p, c) for k, p, c in frames(n)}
    wanted = set(topics) if topics is not None else None
    types = {'/physics_step': 'geometry_msgs/msg/WrenchStamped',
             '/tool_pose': 'geometry_msgs/msg/PoseStamped',
             '/particles': 'sensor_msgs/msg/PointCloud2',
             '/rest_particles': 'sensor_msgs/msg/PointCloud2',
             '/rest_surfaces': 'visualization_msgs/msg/MarkerArray',
             '/simulator_events': 'std_msgs/msg/String'}
    with SessionWriter(path, fsync=False) as writer:
        ch = {t: writer.add_topic(t, ty, QOS) for t, ty in types.items()
              if wanted is None or t in wanted}
        writer.add_metadata(SESSION_METADATA, {'session_id': session_id, 'session_format': '1',
                                               'software_version': '0.1.0', 'model_hash': 'ab'}
                            if metadata is None else metadata)
        writer.add_metadata('parameters:/simulator', {'dt': '0.001', 'physics_rate': '1000.0'}
                            if parameters is None else parameters)

        def add(topic: str, stamp: int, msg, sequence: int = 0, log: int | None = None) -> None:
            if topic in ch:
                data = msg if isinstance(msg, bytes) else bytes(serialize_message(msg))
                writer.add_message(ch[topic], stamp + 200_000 if log is None else log, stamp,
                                   data, sequence)

        add('/rest_particles', T0, point_cloud(REST, REST_ORGANS, T0, 'scene'))
        encoder = MarkerArrayEncoder(TRIANGLES, OFFSETS, COLORS, ORGANS, 'scene')
        add('/rest_surfaces', T0, encoder.encode(REST, T0))
        add('/simulator_events', T0, String(data=json.dumps({'event': 'start', 'steps': 0})))
        writer.flush_chunk()
        for k in range(n):
            stamp, log = int(stamps[k]), int(received[k])
            add('/tool_pose', stamp, pose_stamped(poses[k], np.array([0, 0, 0, 1.0]), stamp,
                                                  'scene'), log=log)
            add('/physics_step', stamp, wrench_stamped(forces[k], np.zeros(3), stamp, 'scene'),
                k + 1, log)
            if k in clouds:
                positions, contact = clouds[k]
                add('/particles', stamp, point_cloud(positions, REST_ORGANS, stamp, 'scene',
                                                     contact), log=log)
            if k % 500 == 499:
                writer.flush_chunk()
        if losses is not None:
            writer.add_metadata(LOSSES_METADATA, losses)
    return path


@pytest.fixture(scope='module')
def known(tmp_path_factory) -> Path:
    return write_session(tmp_path_factory.mktemp('grade') / 'known.mcap')


@pytest.fixture(scope='module')
def rubric_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp('rubric') / 'rubric.yaml'
    path.write_text(yaml.safe_dump(RUBRIC))
    return path


@pytest.fixture(scope='module')
def report(known, rubric_file) -> dict:
    return grade.grade_session(known, rubric_file)


# --- metrics -------------------------------------------------------------------------------------

def test_known_session_metrics_match_the_values_computed_by_hand(report):
    magnitude = np.linalg.norm(step_forces(), axis=1)
    held = magnitude > 0
    assert report['duration_s'] == 3.0 and report['physics_steps'] == N_STEPS
    force = report['force']
    assert force['peak_n'] == 2.0 and force['peak_time_s'] == 1.25
    assert force['mean_n'] == pytest.approx(magnitude.sum() / N_STEPS, rel=1e-5)  # 1 ms each
    assert force['rms_n'] == pytest.approx(math.sqrt((magnitude ** 2).mean()), rel=1e-5)
    assert force['contact_mean_n'] == pytest.approx(magnitude[held].mean(), rel=1e-5)
    assert force['contact_rms_n'] == pytest.approx(math.sqrt((magnitude[held] ** 2).mean()),
                                                   rel=1e-5)
    # liver: 1 s held plus the 20 ms bounce, which the 50 ms debounce joins to the same contact
    assert report['contact'] == {'time_s': 1.04, 'contacts': 2}
    liver, gallbladder, kidney = (report['organs'][o] for o in ORGANS)
    assert liver == {'contact_time_s': 1.02, 'contacts': 1, 'safe_force_n': 1.5,
                     'time_above_safe_s': 0.5, 'max_indentation_m': pytest.approx(0.004, 1e-6)}
    assert kidney == {'contact_time_s': 0.02, 'contacts': 1, 'safe_force_n': 2.0,
                      'time_above_safe_s': 0.0, 'max_indentation_m': 0.0}
    assert gallbladder['contact_time_s'] == 0.0 and gallbladder['max_indentation_m'] == 0.0
    assert gallbladder['safe_force_n'] is None and gallbladder['time_above_safe_s'] is None
    tool = report['tool']
    assert tool['path_length_m'] == pytest.approx(SPEED * 2.999, rel=1e-4)
    assert tool['mean_speed_m_s'] == pytest.approx(SPEED, rel=1e-4)
    assert tool['max_speed_m_s'] == pytest.approx(SPEED, rel=1e-3)
    assert tool['movements'] == 1 and tool['frame_ids'] == ['scene']
    assert report['events'] == {'start': 1}
    assert any('no safe force for gallbladder' in w for w in report['warnings'])


def test_rubric_items_pass_and_fail_as_their_limits_say(report):
    results = {(i['item'], i.get('organ')): (i['value'], i['passed']) for i in report['items']}
    assert results == {
        ('duration', None): (3.0, False),                     # longer than 2 s
        ('peak_force', None): (2.0, True),
        ('smoothness', None): (report['tool']['smoothness_sparc'], True),
        ('time_above_safe_force', 'liver'): (0.5, False),     # 0.5 s > 0.4 s
        ('contact_time', 'liver'): (1.02, True),
        ('time_above_safe_force', 'kidney'): (0.0, True)}
    assert report['passed'] is False
    assert (report['items_passed'], report['items_evaluated']) == (4, 6)


def test_items_of_an_organ_the_scene_lacks_are_not_applicable(known, tmp_path, capsys):
    # the spleen is not in the session's scene: its items neither pass nor fail nor count
    rubric = tmp_path / 'rubric.yaml'
    rubric.write_text(yaml.safe_dump({**RUBRIC, 'organs': {
        **RUBRIC['organs'], 'spleen': {'safe_force_n': 1.0, 'max_time_above_safe_s': 0.5,
                                       'min_contact_s': 1.0}}}))
    report = grade.grade_session(known, rubric)
    spleen = [i for i in report['items'] if i.get('organ') == 'spleen']
    assert [(i['item'], i['value'], i['passed'], i['applicable']) for i in spleen] == [
        ('time_above_safe_force', None, None, False), ('contact_time', None, None, False)]
    assert all(i['applicable'] for i in report['items'] if i.get('organ') != 'spleen')
    assert (report['items_passed'], report['items_evaluated']) == (4, 6)
    assert any('spleen, which is not in this session' in w for w in report['warnings'])
    assert report_json(report) == report_json(grade.grade_session(known, rubric))
    other = write_session(tmp_path / 'other.mcap', session_id='other', n=1500)
    out = tmp_path / 'out'
    assert cli.main(['grade', str(known), str(other), '--rubric', str(rubric),
                     '--out', str(out)]) == 0
    page = (out / 'known.html').read_text()
    assert page.count('<span class="na">n/a</span>') == 2 and '2 not applicable' in page
    with open(out / 'sessions.csv', newline='') as f:
        rows = list(csv.DictReader(f))
    assert [(r['item_spleen_contact_time'], r['item_liver_time_above_safe_force'],
             r['item_duration']) for r in rows] == [('n/a', 'fail', 'fail'),
                                                    ('n/a', 'pass', 'pass')]


def test_the_physics_rate_reached_is_graded_and_a_slow_one_warned(known, report, tmp_path,
                                                                  rubric_file):
    assert (report['physics_rate_hz'], report['physics_target_hz'],
            report['real_time_factor']) == (1000.0, 1000.0, 1.0)
    assert not any('physics reached' in w for w in report['warnings'])
    # steps received every 2 ms: half the configured rate, the tissue at half real time
    slow = write_session(tmp_path / 'slow.mcap', session_id='slow', n=1500,
                         received=T0 + np.arange(1500) * 2 * MS)
    graded = grade.grade_session(slow, rubric_file)
    assert (graded['physics_rate_hz'], graded['real_time_factor']) == (500.0, 0.5)
    warning, = [w for w in graded['warnings'] if 'physics reached' in w]
    assert '500 of its 1000 Hz' in warning and 'linear contact model' in warning
    # a pause of 5 s (no step) is not slow physics
    received = T0 + np.arange(1500) * MS
    received[700:] += 5000 * MS
    paused = grade.grade_session(write_session(tmp_path / 'paused.mcap', n=1500,
                                               received=received), rubric_file)
    assert paused['physics_rate_hz'] == pytest.approx(1499 / 1.598, rel=1e-5)
    assert not any('physics reached' in w for w in paused['warnings'])
    # no physics_rate recorded: the rate is given, not compared
    bare = grade.grade_session(write_session(tmp_path / 'bare.mcap', n=1500,
                                             parameters={'dt': '0.001'}), rubric_file)
    assert (bare['physics_rate_hz'], bare['physics_target_hz']) == (1000.0, None)
    assert any('no valid simulator parameter physics_rate' in w for w in bare['warnings'])
    out = tmp_path / 'out'
    assert cli.main(['grade', str(known), str(slow), '--rubric', str(rubric_file),
                     '--out', str(out)]) == 0
    assert 'physics rate reached' in (out / 'slow.html').read_text()
    with open(out / 'sessions.csv', newline='') as f:
        rows = list(csv.DictReader(f))
    assert [(r['physics_rate_hz'], r['real_time_factor']) for r in rows] == [
        ('1000.0', '1.0'), ('500.0', '0.5')]


def test_a_session_without_contact_grades_to_zero_contact(tmp_path, rubric_file):
    report = grade.grade_session(write_session(tmp_path / 'idle.mcap', n=400), rubric_file)
    assert report['contact'] == {'time_s': 0.0, 'contacts': 0}
    assert report['force']['peak_n'] == 0.0 and report['force']['contact_mean_n'] is None
    assert all(m['contact_time_s'] == 0.0 for m in report['organs'].values())
    results = {(i['item'], i.get('organ')): i['passed'] for i in report['items']}
    assert results[('contact_time', 'liver')] is False
    assert results[('time_above_safe_force', 'liver')] is True


def test_steps_are_attributed_to_the_nearest_frame_of_their_own_run():
    t = np.arange(20) * 0.01
    in_contact = np.zeros(20, bool)
    in_contact[2:8] = in_contact[10:13] = in_contact[15:18] = True
    frame_t = np.array([0.03, 0.07, 0.09, 0.16])
    frame_organs = np.array([[1, 0], [0, 1], [1, 1], [1, 0]], bool)
    organs, unresolved = attribute_steps(t, in_contact, frame_t, frame_organs)
    # run 2-7: frames 0.03 (organ 0) and 0.07 (organ 1); the frame at 0.09 is out of contact
    assert organs[2:6, 0].all() and not organs[2:6, 1].any()
    assert organs[6:8, 1].all() and not organs[6:8, 0].any()
    assert unresolved.tolist() == [10, 11, 12]  # no frame inside this run
    assert not organs[10:13].any()
    assert organs[15:18, 0].all() and not organs[15:18, 1].any()
    assert not organs[~in_contact].any()


def test_a_frame_does_not_attribute_steps_across_a_gap_in_the_steps():
    # one run of contact flags, but no step came for 1 s in its middle (a pause, or steps the
    # recording lost): the liver frame before the gap says nothing of the steps after it
    # (nor does a frame received in the gap, 0.4 s before the steps resume)
    t = np.concatenate([np.arange(50), 150 + np.arange(50)]) * 0.01
    organs, unresolved = attribute_steps(t, np.ones(100, bool), np.array([0.1, 1.1]),
                                               np.array([[True, False], [False, True]]))
    assert organs[:50, 0].all() and not organs[:, 1].any() and not organs[50:].any()
    assert unresolved.tolist() == list(range(50, 100))


def test_a_step_held_on_two_organs_counts_for_both_and_debounce_joins_runs():
    t = np.arange(10) * 0.01
    in_contact = np.array([0, 1, 1, 0, 1, 1, 0, 0, 0, 1], bool)
    organs, unresolved = attribute_steps(t, in_contact, np.array([0.02]),
                                               np.array([[True, True]]))
    assert organs[1:3].all() and len(unresolved) == 3
    w = step_durations(t, 0.01)
    joined = episodes(in_contact, t, w, 0.015)  # the 10 ms gap is joined, 30 ms is not
    assert np.array(joined) == pytest.approx(np.array([[0.01, 0.06], [0.09, 0.10]]))
    assert len(episodes(in_contact, t, w, 0.0)) == 3


def test_times_are_receive_times_whatever_the_stamps_say(tmp_path, rubric_file):
    # 1.5 s at 1 N in the liver, 2 N from 0.5 to 1 s (liver safe force 1.5 N); the steps are
    # received at 1 kHz throughout
    forces = np.zeros((1500, 3))
    forces[:, 1] = 1.0
    forces[500:1000, 1] = 2.0
    received = T0 + np.arange(1500) * MS
    # the device sent no pose from 0.5 to 1 s: the simulator stepped on at the last one, and
    # each step bears its stamp
    stall = received.copy()
    stall[500:1000] = stall[499]
    # a restarted driver: its stamps start 100 s earlier, after a 0.2 s pause of the steps
    restart = received.copy()
    restart[750:] += 200 * MS
    restart_stamps = restart.copy()
    restart_stamps[750:] -= 100_000 * MS
    for name, stamps, times in (('stall', stall, received), ('restart', restart_stamps, restart)):
        report = grade.grade_session(write_session(tmp_path / f'{name}.mcap', n=1500,
                                                   forces=forces, stamps=stamps,
                                                   received=times), rubric_file)
        liver = report['organs']['liver']
        if name == 'stall':
            assert report['duration_s'] == pytest.approx(1.5)
            assert liver['contact_time_s'] == pytest.approx(1.5)
            assert liver['time_above_safe_s'] == pytest.approx(0.5)
            assert report['force']['mean_n'] == pytest.approx(4 / 3, rel=1e-4)
            assert report['contact']['contacts'] == 1
        else:   # the pause (longer than a step may last) splits the contact
            for gap in (0.12, 0.14):     # which leaves less than the debounce between them
                t = np.concatenate([np.arange(500), 500 + gap * 1e3 + np.arange(500)]) * 1e-3
                w = step_durations(t, 1e-3)
                assert len(episodes(np.ones(1000, bool), t, w, 0.05)) == 2
            assert report['duration_s'] == pytest.approx(1.7)
            # the step before the pause lasts 0.1 s (the longest a step may), not 1 ms
            total = sum(o['contact_time_s'] for o in report['organs'].values())
            assert total == pytest.approx(1.5 - 0.001 + 0.1)
            # no frame of the contact before the pause shows contact: its steps go to the organ
            # of the rest particle nearest to the tool; the liver frames after it decide the rest
            tool = tool_positions(750)
            nearest = REST_ORGANS[np.argmin(np.linalg.norm(tool[:, None] - REST, axis=2), axis=1)]
            w = np.full(750, 0.001)
            w[-1] = 0.1
            assert 0 < w[nearest != 0].sum() < 0.1
            assert liver['contact_time_s'] == pytest.approx(w[nearest == 0].sum() + 0.75,
                                                            abs=1e-3)
            assert report['contact']['contacts'] == 2


def test_a_value_at_its_limit_passes_as_the_report_shows_it(tmp_path):
    # exactly 300 steps of 1 ms above the safe force: 0.30000000000000004 s summed
    forces = np.zeros((2000, 3))
    forces[1000:1400, 1] = 1.0     # on the liver (the particle frames show it)
    forces[1007:1307, 1] = 2.0
    rubric = tmp_path / 'rubric.yaml'
    rubric.write_text(yaml.safe_dump({'organs': {'liver': {'safe_force_n': 1.5,
                                                           'max_time_above_safe_s': 0.3}}}))
    report = grade.grade_session(write_session(tmp_path / 'limit.mcap', n=2000, forces=forces),
                                 rubric)
    item, = report['items']
    assert item['value'] == item['limit'] == 0.3 and item['passed'] and report['passed']


def test_sparc_of_a_gaussian_speed_profile_is_its_analytic_arc_length():
    sigma, fs = 0.2, 100.0
    t = np.arange(-1.5, 1.5, 1 / fs)
    speed = np.exp(-t ** 2 / (2 * sigma ** 2))
    # |FT| normalised: exp(-2 pi^2 sigma^2 f^2), below 0.05 from f_c on (under 10 Hz)
    f_c = math.sqrt(math.log(1 / 0.05) / (2 * math.pi ** 2 * sigma ** 2))
    slope = lambda f: -4 * math.pi ** 2 * sigma ** 2 * f * math.exp(  # noqa: E731
        -2 * math.pi ** 2 * sigma ** 2 * f ** 2)
    arc = quad(lambda f: math.sqrt((1 / f_c) ** 2 + slope(f) ** 2), 0, f_c)[0]
    assert sparc(speed, fs) == pytest.approx(-arc, rel=0.01)


def test_tremor_makes_a_reach_less_smooth_and_jitter_does_not():
    t = np.arange(0, 2.0, 1e-3)
    s = t / 2.0
    reach = 0.2 * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)  # minimum jerk, 20 cm in 2 s
    line = np.stack([reach, np.zeros_like(t), np.zeros_like(t)], axis=1)
    smooth = tool_track(t, line).smoothness_sparc
    tremor = line + 0.001 * np.sin(2 * np.pi * 6 * t)[:, None] * [1, 0, 0]  # 1 mm at 6 Hz
    jitter = line + np.random.default_rng(1).normal(scale=2e-5, size=line.shape)
    assert -1.6 < smooth < -1.2  # about -1.4 for minimum jerk
    assert tool_track(t, tremor).smoothness_sparc < smooth - 0.5
    assert tool_track(t, jitter).smoothness_sparc == pytest.approx(smooth, abs=0.05)
    assert tool_track(t, line).path_length_m == pytest.approx(0.2, rel=1e-3)


def test_smoothness_of_a_minimum_jerk_reach_does_not_depend_on_its_size():
    # a small, slow reach keeps its whole speed profile (cut at the movement threshold of
    # 5 mm/s, a 5 mm reach in 1 s scored -1.93 against -1.41 for 5 cm)
    t = np.arange(0, 1.0 + 1e-9, 1e-3)
    shape = 10 * t ** 3 - 15 * t ** 4 + 6 * t ** 5
    whole = sparc(np.gradient(shape, 1e-3)[::10], 100.0)
    assert whole == pytest.approx(-1.406, abs=0.002)
    for size in (0.005, 0.05, 0.2):
        line = np.stack([size * shape, np.zeros_like(t), np.zeros_like(t)], axis=1)
        track = tool_track(t, line)
        assert track.movements == 1 and track.smoothness_sparc == pytest.approx(whole, abs=0.01)


# --- reports -------------------------------------------------------------------------------------

def test_cli_writes_identical_json_twice_self_contained_html_and_a_csv(known, rubric_file,
                                                                      tmp_path, capsys):
    other = write_session(tmp_path / 'other.mcap', session_id='other', n=1500)
    out = tmp_path / 'reports'
    args = ['grade', str(known), str(other), '--rubric', str(rubric_file), '--out', str(out)]
    assert cli.main(args) == 0
    first = (out / 'known.json').read_bytes()
    printed = capsys.readouterr().out
    assert str(out / 'known.html') in printed and str(out / 'sessions.csv') in printed
    assert cli.main(args) == 0
    assert (out / 'known.json').read_bytes() == first
    assert json.loads(first) == grade.grade_session(known, rubric_file)
    page = (out / 'known.html').read_text()
    assert page.count('data:image/png;base64,') == 4
    assert 'http://' not in page and 'https://' not in page and '<script' not in page
    assert 'liver: at most 0.4 s above 1.5 N' in page and 'fail' in page
    with open(out / 'sessions.csv', newline='') as f:
        rows = list(csv.DictReader(f))
    assert [r['session_id'] for r in rows] == ['known', 'other']
    assert float(rows[0]['liver_time_above_safe_s']) == 0.5
    assert float(rows[1]['duration_s']) == 1.5


def test_reports_of_files_of_one_session_do_not_overwrite_each_other(rubric_file, tmp_path):
    # a session and its recovered copy keep the session id; files of one name in two folders
    session = write_session(tmp_path / 'x.mcap', session_id='x', n=1500)
    recovered = write_session(tmp_path / 'x.recovered.mcap', session_id='x', n=1000)
    (tmp_path / 'b').mkdir()
    elsewhere = write_session(tmp_path / 'b' / 'x.mcap', session_id='y', n=500)
    out = tmp_path / 'out'
    assert cli.main(['grade', str(session), str(recovered), str(elsewhere),
                     str(tmp_path / 'b' / '..' / 'x.mcap'),     # x.mcap again: graded once
                     '--rubric', str(rubric_file), '--out', str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        'sessions.csv', 'x-2.html', 'x-2.json', 'x.html', 'x.json', 'x.recovered.html',
        'x.recovered.json']
    steps = {name: json.loads((out / f'{name}.json').read_text())['physics_steps']
             for name in ('x', 'x.recovered', 'x-2')}
    assert steps == {'x': 1500, 'x.recovered': 1000, 'x-2': 500}
    with open(out / 'sessions.csv', newline='') as f:
        rows = list(csv.DictReader(f))
    assert [(r['session_id'], r['file']) for r in rows] == [
        ('x', 'x.mcap'), ('x', 'x.recovered.mcap'), ('y', 'x.mcap')]


def test_default_rubric_covers_the_default_scene(known):
    scene = yaml.safe_load((REPO / 'config/scenes/default.yaml').read_text())
    rubric = load_rubric(default_rubric_path())
    assert default_rubric_path() == REPO / 'config' / 'rubric.yaml'
    assert set(rubric.organs) == {o['name'] for o in scene['organs']}
    assert all(rule.safe_force_n for rule in rubric.organs.values())
    report = grade.grade_session(known)
    assert report['rubric']['name'] == rubric.name and report['items']


def test_a_corrupt_chunk_in_the_middle_is_skipped_and_reported(tmp_path, rubric_file, capsys):
    path = write_session(tmp_path / 'damaged.mcap', session_id='damaged')
    chunks = sorted(reading.read_summary(path).chunk_indexes, key=lambda c: c.chunk_start_offset)
    middle = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    spot = middle.chunk_start_offset + middle.chunk_length // 2
    data[spot:spot + 16] = bytes(16)
    path.write_bytes(bytes(data))
    assert cli.main(['grade', str(path), '--rubric', str(rubric_file),
                     '--out', str(tmp_path)]) == 0
    report = json.loads((tmp_path / 'damaged.json').read_text())
    assert report['physics_steps'] == N_STEPS - 500
    assert any('unreadable' in w for w in report['warnings'])
    assert any('physics steps are not in the recording' in w for w in report['warnings'])
    assert 'unreadable' in (tmp_path / 'damaged.html').read_text()


def test_messages_the_recorder_lost_are_warned_about(known, report, tmp_path, rubric_file):
    poses = TopicLosses()
    for sequence in (1, 2, 3, 10, 11, 40):
        poses.add(sequence, lambda: 1)
    losses = losses_record({'/tool_pose': poses, '/physics_step': TopicLosses()})
    path = write_session(tmp_path / 'lossy.mcap', losses=losses | {'/particles': 'nonsense'})
    warnings = grade.grade_session(path, rubric_file)['warnings']
    lost = [w for w in warnings if 'lost by the recorder' in w]
    assert lost == ["34 messages of /tool_pose lost by the recorder (2 gaps in its publishers' "
                    'sequence numbers)']
    assert any(w.startswith("lossy.mcap: the recorder's loss record of /particles does not "
                            'read') for w in warnings)
    # a file without the record (an older recorder) grades as before
    assert not any('recorder' in w for w in report['warnings'])


def test_sample_session_grades_twice_to_the_same_plausible_json(tmp_path):
    sample = REPO / 'bags' / 'sample_session.mcap'
    if not sample.exists():
        pytest.skip(f'{sample} is not there yet (recorded from the demo by the lead)')
    assert cli.main(['grade', str(sample), '--out', str(tmp_path / 'a')]) == 0
    assert cli.main(['grade', str(sample), '--out', str(tmp_path / 'b')]) == 0
    (first,) = (tmp_path / 'a').glob('*.json')
    assert first.read_bytes() == (tmp_path / 'b' / first.name).read_bytes()
    report = json.loads(first.read_text())
    assert report['duration_s'] > 0 and report['organs']['liver']['contact_time_s'] > 0


# --- bad input -----------------------------------------------------------------------------------

def _cut(known: Path, tmp: Path) -> Path:
    path = tmp / 'cut.mcap'
    path.write_bytes(known.read_bytes()[:known.stat().st_size // 2])
    return path


def _damaged_summary(known: Path, tmp: Path) -> Path:
    path = tmp / 'damaged.mcap'
    data = bytearray(known.read_bytes())
    data[-60] ^= 0xFF  # in the summary offsets, which the summary CRC covers
    path.write_bytes(bytes(data))
    return path


def _text(known: Path, tmp: Path) -> Path:
    path = tmp / 'scene.mcap'
    path.write_text('organs: []\n')
    return path


def _foreign(known: Path, tmp: Path) -> Path:
    path = tmp / 'foreign.mcap'
    with SessionWriter(path, fsync=False) as writer:
        channel = writer.add_topic('/chatter', 'std_msgs/msg/String', QOS)
        writer.add_message(channel, T0, T0, bytes(serialize_message(String(data='hi'))))
    return path


def _session(**kwargs):
    return lambda known, tmp: write_session(tmp / 'variant.mcap', n=200, **kwargs)


@pytest.mark.parametrize('make, problem', [
    (lambda known, tmp: tmp / 'missing.mcap', 'missing.mcap: no such file'),
    (_text, 'not an MCAP file'),
    (_cut, 'truncated (no footer'),
    (_damaged_summary, 'damaged summary (CRC mismatch)'),
    (_foreign, "not a workstation session (no 'haptic_anatomy_session' metadata"),
    (_session(topics=['/tool_pose', '/particles', '/rest_particles', '/rest_surfaces']),
     'no topic physics_step in the recording'),
    (_session(metadata={'session_id': 'old'}), 'session format absent'),
    (_session(metadata={'session_id': 'new', 'session_format': '2'}), 'session format 2 '),
])
def test_bad_files_exit_2_with_a_one_line_message(known, tmp_path, capsys, make, problem):
    path = make(known, tmp_path)
    assert cli.main(['grade', str(path), '--out', str(tmp_path / 'out')]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('haptic-anatomy grade: error: ')
    assert problem in lines[0] and 'Traceback' not in captured.err
    if make is _cut:
        assert f'haptic-anatomy recover {path}' in lines[0]


@pytest.mark.parametrize('content, problem', [
    (None, 'no such rubric file'),
    ('organs: [liver\n', 'not valid YAML at line 2, column 1: '),
    ('- 1\n', 'a rubric is a mapping'),
    ('max_peak_force: 3\n', 'unknown field max_peak_force'),
    ('max_peak_force_n: -1\n', 'max_peak_force_n: must be a number > 0, got -1'),
    ('max_peak_force_n: 5e0\n', "got '5e0' (YAML reads 5e0 as text: write it with a point"),
    ('min_smoothness_sparc: 1\n', 'min_smoothness_sparc: must be a number <= 0, got 1'),
    ('', 'a rubric is a mapping of fields, got an empty file'),
    ('organs: {liver: {safe_force_n: soft}}\n', "organs.liver.safe_force_n: must be a number"),
    ('organs: {liver: {max_time_above_safe_s: 1}}\n',
     'organs.liver.max_time_above_safe_s: needs organs.liver.safe_force_n'),
    ('organs: {liver: {min_contact: 1}}\n', 'organs.liver: unknown field min_contact'),
    ('contact_debounce_s: true\n', 'contact_debounce_s: must be a number >= 0, got True'),
])
def test_bad_rubrics_exit_2_naming_the_field(known, tmp_path, capsys, content, problem):
    path = tmp_path / 'rubric.yaml'
    if content is not None:
        path.write_text(content)
    assert cli.main(['grade', str(known), '--rubric', str(path), '--out', str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f'{path}: ' in err and problem in err and 'Traceback' not in err, err
    assert not list(tmp_path.glob('*.json'))
    with pytest.raises(InputError):
        load_rubric(path)


def test_command_line_grades_the_good_file_and_refuses_the_missing_one(known, rubric_file,
                                                                       tmp_path):
    proc = subprocess.run([sys.executable, '-m', 'haptic_anatomy.cli', 'grade', str(known),
                           str(tmp_path / 'missing.mcap'), '--rubric', str(rubric_file),
                           '--out', str(tmp_path)], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and 'Traceback' not in proc.stderr
    assert proc.stderr.strip() == (f'haptic-anatomy grade: error: {tmp_path / "missing.mcap"}: '
                                   'no such file')
    assert (tmp_path / 'known.json').read_bytes() == report_json(
        grade.grade_session(known, rubric_file)).encode()
