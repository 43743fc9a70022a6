"""Issue 7: bad input, fuzzed with hypothesis. Layout files, agent configs, garbage bags.

Only the documented errors may come out: LayoutError for layouts, ConfigError for agent
configs, exit code 2 with a one-line message for bag_report / bag_replay. Example counts are
kept small (CI budget); a failure prints the input that caused it.
"""
import contextlib
import copy
import io
import math
import os
import pathlib
import tempfile

import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from ros_helpers import ROOT

# MUSCLE_NAF_FUZZ_EXAMPLES=2000 for a longer hunt than CI's.
EXAMPLES = int(os.environ.get('MUSCLE_NAF_FUZZ_EXAMPLES', '40'))
FUZZ = settings(max_examples=EXAMPLES, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

scalars = (st.none() | st.booleans() | st.integers(-10**12, 10**12)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
           | st.sampled_from(['rest', 'auto', 'linear', 'thelen2003', 'ring', '1e-3', '.nan',
                              '', 'true', '-1']))
values = st.recursive(scalars, lambda c: st.lists(c, max_size=5)
                      | st.dictionaries(st.text(max_size=8) | st.integers(), c, max_size=4),
                      max_leaves=12)


def mutate(base: dict, keys: list, data) -> dict:
    """Replace, delete or add a few (possibly nested) entries of a valid document."""
    doc = copy.deepcopy(base)
    for _ in range(data.draw(st.integers(1, 3))):
        action = data.draw(st.sampled_from(['replace', 'delete', 'add', 'nested']))
        key = data.draw(st.sampled_from(keys))
        if action == 'replace':
            doc[key] = data.draw(values)
        elif action == 'delete':
            doc.pop(key, None)
        elif action == 'add':
            doc[data.draw(st.text(max_size=10))] = data.draw(values)
        else:
            target = doc.get(key)
            if isinstance(target, dict) and target:
                k = data.draw(st.sampled_from(sorted(target, key=str)))
                target[k] = data.draw(values)
            elif isinstance(target, list) and target:
                i = data.draw(st.integers(0, len(target) - 1))
                target[i] = data.draw(values)
            else:
                doc[key] = data.draw(values)
    return doc


# --- layouts -----------------------------------------------------------------------------
LAYOUTS = sorted((ROOT / 'config' / 'layouts').glob('*.yaml'))


def layout_doc(name):
    return yaml.safe_load((ROOT / 'config' / 'layouts' / f'{name}.yaml').read_text())


@FUZZ
@given(data=st.data(), name=st.sampled_from([p.stem for p in LAYOUTS]))
def test_mutated_layouts_give_a_layout_or_a_layout_error(data, name):
    from muscle_sim_node.layout import TOP_KEYS, Layout, LayoutError, layout_from_dict
    base = layout_doc(name)
    doc = mutate(base, sorted(TOP_KEYS), data)
    try:
        layout = layout_from_dict(doc, source='fuzz')
    except LayoutError as err:
        assert '\n' not in str(err).strip() or 'YAML' in str(err)
        return
    assert isinstance(layout, Layout)
    assert layout.num_muscles == len(layout.anchors) >= 1
    assert all(math.isfinite(v) for v in (layout.mass, layout.control_period,
                                          layout.success_threshold))
    ACCEPTED.append(layout)


ACCEPTED = []  # layouts the fuzzer got accepted: the simulator must run them


def test_fuzzed_layouts_that_validate_also_simulate():
    """What validation accepts, the simulator runs (a sim node would crash otherwise)."""
    import numpy as np
    from muscle_sim_node.layout import LayoutError
    from muscle_sim_node.task import MuscleTask
    for layout in ACCEPTED[:8]:
        try:
            task = MuscleTask(layout, seed=0)
        except LayoutError:
            continue  # refused with the documented error (e.g. by the motion domain)
        task.reset()
        r = task.step(np.full(task.num_muscles, 0.5))
        assert r.step == 1 and np.all(np.isfinite(r.point_mass))


@FUZZ
@given(doc=values)
def test_random_documents_are_refused_as_layouts(doc):
    from muscle_sim_node.layout import LayoutError, layout_from_dict
    try:
        layout_from_dict(doc, source='fuzz')
    except LayoutError:
        pass


@FUZZ
@given(text=st.text(max_size=300) | st.binary(max_size=300).map(
    lambda b: b.decode('latin-1')), raw=st.booleans(), blob=st.binary(max_size=200))
def test_random_layout_files_give_layout_error_only(text, raw, blob):
    from muscle_sim_node.layout import LayoutError, load_layout
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / 'fuzz_layout.yaml'
        if raw:
            path.write_bytes(blob)
        else:
            path.write_text(text, encoding='utf-8')
        try:
            load_layout(str(path))
        except LayoutError:
            pass


@FUZZ
@given(data=st.data())
def test_layout_overrides_give_layout_error_only(data):
    from muscle_sim_node.layout import OVERRIDABLE, LayoutError, load_layout
    key = data.draw(st.sampled_from(sorted(OVERRIDABLE) + ['anchors', 'bogus']))
    value = data.draw(values)
    try:
        load_layout('point2d_6', **{key: value})
    except LayoutError:
        pass


# --- agent configs -------------------------------------------------------------------------
def agent_doc():
    return yaml.safe_load((ROOT / 'config' / 'agent.yaml').read_text())


@FUZZ
@given(data=st.data())
def test_mutated_agent_configs_give_a_config_or_a_config_error(data):
    from naf_agent_node.config import FIELD_TYPES, AgentConfig, ConfigError, config_from_dict
    base = agent_doc()
    flat = {k: v for section in base.values() for k, v in section.items()}
    doc = mutate(flat if data.draw(st.booleans()) else base,
                 sorted(FIELD_TYPES) + sorted(base), data)
    try:
        cfg = config_from_dict(doc, source='fuzz')
    except ConfigError as err:
        assert '\n' not in str(err)
        return
    assert isinstance(cfg, AgentConfig)


@FUZZ
@given(text=st.text(max_size=300), blob=st.binary(max_size=200), raw=st.booleans(),
       overrides=st.lists(st.text(max_size=20), max_size=3))
def test_random_agent_config_files_and_overrides_give_config_error_only(text, blob, raw,
                                                                        overrides):
    from naf_agent_node.config import ConfigError, load_agent_config
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / 'agent.yaml'
        if raw:
            path.write_bytes(blob)
        else:
            path.write_text(text, encoding='utf-8')
        for args in ((path, ()), (ROOT / 'config' / 'agent.yaml', overrides)):
            try:
                load_agent_config(*args)
            except ConfigError as err:
                assert '\n' not in str(err)


@FUZZ
@given(key=st.sampled_from(['lr', 'hidden_mu', 'batch_size', 'l_diag', 'curriculum', 'gamma',
                            'buffer_capacity', 'hidden_model', 'ou_sigma_start']),
       value=st.text(max_size=15) | st.sampled_from(['.nan', '-.inf', '1e400', '[1, -2]', '[]',
                                                     '{a: 1}', '0x10', '1_000', 'null']))
def test_override_values_give_config_error_only(key, value):
    from naf_agent_node.config import ConfigError, load_agent_config
    try:
        load_agent_config(ROOT / 'config' / 'agent.yaml', [f'{key}={value}'])
    except ConfigError as err:
        assert '\n' not in str(err)


# --- garbage bags ----------------------------------------------------------------------------
def write_small_bag(folder: pathlib.Path, storage: str) -> pathlib.Path:
    """A small, valid bag (std_msgs/String on one topic), made with rosbags."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    bag = folder / f'good_{storage}'
    with Writer(bag, version=8, storage_plugin=plugin) as writer:
        conn = writer.add_connection('/chatter', 'std_msgs/msg/String', typestore=store)
        msg = store.types['std_msgs/msg/String']
        for i in range(50):
            writer.write(conn, 1000 + i, store.serialize_cdr(msg(data=f'hello {i}' * 20),
                                                             'std_msgs/msg/String'))
    return bag


def run_main(module, argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = module.main(argv)
    return code, out.getvalue(), err.getvalue()


@settings(max_examples=max(30, EXAMPLES // 4), deadline=None)
@given(kind=st.sampled_from(['random_file', 'random_metadata', 'random_storage',
                             'truncated', 'flipped']),
       storage=st.sampled_from(['mcap', 'sqlite3']), blob=st.binary(max_size=400),
       cut=st.floats(0.0, 0.999), seed=st.integers(0, 2**16))
def test_garbage_bags_exit_2_with_one_line(kind, storage, blob, cut, seed):
    import random
    from muscle_naf import bag_replay, bag_report
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        bag = write_small_bag(tmp, storage)
        data_file = next(p for p in bag.iterdir() if p.suffix in ('.mcap', '.db3'))
        if kind == 'random_file':
            target = tmp / f'garbage.{"mcap" if storage == "mcap" else "db3"}'
            target.write_bytes(blob)
        elif kind == 'random_metadata':
            (bag / 'metadata.yaml').write_bytes(blob)
            target = bag
        elif kind == 'random_storage':
            data_file.write_bytes(blob)
            target = bag
        elif kind == 'truncated':
            raw = data_file.read_bytes()
            data_file.write_bytes(raw[:int(len(raw) * cut)])
            target = bag
        else:  # some bytes flipped
            raw = bytearray(data_file.read_bytes())
            rng = random.Random(seed)
            for _ in range(8):
                i = rng.randrange(len(raw))
                raw[i] ^= 1 << rng.randrange(8)
            data_file.write_bytes(bytes(raw))
            target = bag
        for module, argv in ((bag_report, [str(target), '--out', str(tmp / 'report')]),
                             (bag_replay, [str(target), '--fast', '--delay', '0'])):
            if module is bag_replay and kind in ('flipped', 'truncated'):
                # The bag may still be readable (sqlite3 tolerates a lost tail, a flipped bit
                # may hit payload bytes): replay would then really publish. Report refuses
                # these bags anyway (no episode data), readable or not.
                continue
            code, out, err = run_main(module, argv)
            # A bag of std_msgs/String holds no episode data: report refuses it too (2).
            assert code == 2, (module.__name__, kind, out, err)
            lines = [ln for ln in err.splitlines() if ': error: ' in ln]
            assert len(lines) == 1 and 'Traceback' not in err, (module.__name__, kind, err)


def test_garbage_bag_commands_exit_2_as_processes(tmp_path):
    """The console scripts themselves: exit status 2 and one line on stderr."""
    import subprocess
    from ros_helpers import ros_env
    from test_faults import executable
    (tmp_path / 'junk.mcap').write_bytes(b'\x89MCAP0\r\n' + b'\x00' * 64)
    for name in ('bag_report', 'bag_replay'):
        res = subprocess.run([executable(name), str(tmp_path / 'junk.mcap')], env=ros_env(),
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2, res.stdout + res.stderr
        assert res.stderr.count('\n') == 1 and f'{name}: error: ' in res.stderr, res.stderr
