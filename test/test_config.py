"""ROS 2 params files and checked settings."""

from __future__ import annotations

import pytest

from piezo_fp_control.config import load_params_files
from piezo_fp_control.control import ControllerParams
from piezo_fp_control.errors import ConfigError
from piezo_fp_control.simulation import load_config


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_defaults_load_and_are_consistent(default_config):
    cfg = default_config
    assert cfg.controller.f_p2f_n == 0.015 and cfg.controller.f_f2p_n == 0.017
    assert cfg.task.desired_force_n == 0.150 and cfg.task.hold_s == 5.0
    assert cfg.stage.control_rate_hz == cfg.controller.control_rate_hz == 1000.0
    # the controller's model is 10-20 % off the plant's, as on hardware
    for nominal, true in ((cfg.controller.nominal_mass_kg, cfg.stage.mass_kg),
                          (cfg.controller.nominal_damping_n_s_per_m,
                           cfg.stage.damping_n_s_per_m),
                          (cfg.controller.nominal_stiffness_n_per_m,
                           cfg.stage.stiffness_n_per_m)):
        assert 0.10 <= abs(nominal / true - 1.0) <= 0.20


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match='file not found'):
        load_params_files([str(tmp_path / 'nope.yaml')])


def test_malformed_yaml_names_the_line(tmp_path):
    path = write(tmp_path, 'bad.yaml', 'fp_controller:\n  ros__parameters:\n    a: [1, 2\n')
    with pytest.raises(ConfigError, match=r'bad.yaml: malformed YAML at line \d'):
        load_params_files([path])


def test_wrong_layout(tmp_path):
    path = write(tmp_path, 'x.yaml', 'fp_controller:\n  lambda_1_per_s: 3.0\n')
    with pytest.raises(ConfigError, match='ros__parameters'):
        load_params_files([path])


def test_unknown_parameter_is_refused(config_files, tmp_path):
    extra = write(tmp_path, 'z.yaml', 'fp_controller:\n  ros__parameters:\n'
                  '    lamda_1_per_s: 3.0\n')
    with pytest.raises(ConfigError, match='lamda_1_per_s: no such parameter of fp_controller'):
        load_config(config_files + [extra])


@pytest.mark.parametrize('text, field', [
    ('    eta_2_n: -1.0\n', 'eta_2_n'),
    ('    lambda_1_per_s: fast\n', 'lambda_1_per_s'),
    ('    f_f2p_n: .nan\n', 'f_f2p_n'),
    ('    debounce_samples: 1.5\n', 'debounce_samples'),
])
def test_bad_value_in_a_file_is_refused_with_its_name(config_files, tmp_path, text, field):
    extra = write(tmp_path, 'z.yaml', 'fp_controller:\n  ros__parameters:\n' + text)
    with pytest.raises(ConfigError, match=field):
        load_config(config_files + [extra])


def test_wildcard_section_and_override_order(config_files, tmp_path):
    extra = write(tmp_path, 'z.yaml', '/**:\n  ros__parameters:\n    f_p2f_n: 0.02\n'
                  'fp_controller:\n  ros__parameters:\n    f_f2p_n: 0.03\n')
    cfg = load_config(config_files + [extra])
    assert cfg.controller.f_p2f_n == 0.02 and cfg.task.f_p2f_n == 0.02
    assert cfg.controller.f_f2p_n == 0.03


def test_inconsistent_nodes_are_refused(config_files, tmp_path):
    extra = write(tmp_path, 'z.yaml', 'fp_controller:\n  ros__parameters:\n'
                  '    control_rate_hz: 500.0\n')
    with pytest.raises(ConfigError, match='control_rate_hz'):
        load_config(config_files + [extra])


def test_error_message_names_field_and_bound():
    with pytest.raises(ConfigError) as info:
        ControllerParams(lambda_2_per_s2=-3.0).validate()
    assert info.value.field == 'lambda_2_per_s2'
    assert '> 0' in str(info.value)


@pytest.mark.parametrize('text, value', [('1.5e-4', 1.5e-4), ('2e-4', 2e-4), ('-1E-4', -1e-4)])
def test_exponent_without_a_dot_is_a_number_as_in_ros(config_files, tmp_path, text, value):
    """YAML 1.1 (PyYAML) reads 2e-4 as a string; ROS 2's params parser as a double."""
    extra = write(tmp_path, 'z.yaml', 'nanocube_sim:\n  ros__parameters:\n'
                  f'    object_position_m: {text}\n')
    assert load_config(config_files + [extra]).stage.object_position_m == value


def test_a_number_is_still_refused_where_an_integer_is_wanted(config_files, tmp_path):
    extra = write(tmp_path, 'z.yaml', 'fp_controller:\n  ros__parameters:\n'
                  '    debounce_samples: 1e0\n')
    with pytest.raises(ConfigError, match='debounce_samples: expected an integer'):
        load_config(config_files + [extra])


def test_errors_name_the_node_not_the_class(config_files):
    with pytest.raises(ConfigError) as info:
        load_config(config_files, {'fp_controller:eta2_n': 1})
    text = str(info.value)
    assert text.startswith('fp_controller:eta2_n: no such parameter of fp_controller')
    assert 'eta_2_n' in text and 'ControllerParams' not in text
    with pytest.raises(ConfigError, match=r'^cell_task:hold_s: must be > 0'):
        load_config(config_files, {'cell_task:hold_s': -1.0})
