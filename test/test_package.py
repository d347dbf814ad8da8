"""The ament_python package is well formed: marker, package.xml, setup.cfg, data files."""

from __future__ import annotations

import configparser
import os
import xml.etree.ElementTree as ET

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_package_xml_format_3_with_every_dependency():
    root = ET.parse(os.path.join(ROOT, 'package.xml')).getroot()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == 'piezo_fp_control'
    deps = {e.text for e in root if e.tag.endswith('depend')}
    for dep in ('rclpy', 'std_msgs', 'geometry_msgs', 'diagnostic_msgs', 'std_srvs',
                'rosgraph_msgs', 'python3-numpy', 'python3-scipy', 'python3-yaml'):
        assert dep in deps, dep
    assert root.find('export/build_type').text == 'ament_python'


def test_marker_and_setup_cfg():
    assert os.path.isfile(os.path.join(ROOT, 'resource', 'piezo_fp_control'))
    cfg = configparser.ConfigParser()
    cfg.read(os.path.join(ROOT, 'setup.cfg'))
    assert cfg['develop']['script_dir'] == '$base/lib/piezo_fp_control'
    assert cfg['install']['install_scripts'] == '$base/lib/piezo_fp_control'


def test_setup_installs_config_and_marker():
    text = open(os.path.join(ROOT, 'setup.py'), encoding='utf-8').read()
    assert "'share/ament_index/resource_index/packages'" in text
    assert "glob('config/*.yaml')" in text
    assert 'simulate = piezo_fp_control.simulate_main:main' in text
