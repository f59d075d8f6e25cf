"""The package tops hold the public API that the README and docs show; each name resolves, and importing a
package top loads nothing heavy until a name is used."""

import subprocess
import sys

import pytest

import coopenv
import perception
import policies


@pytest.mark.parametrize("package", [perception, policies, coopenv], ids=lambda p: p.__name__)
def test_every_public_name_resolves(package):
    for name in package.__all__:
        assert getattr(package, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nothing_here'"):
        package.nothing_here  # noqa: B018


def test_importing_perception_loads_no_torch_until_a_detector_is_asked_for():
    code = ("import sys, perception; assert 'torch' not in sys.modules; perception.Frame; "
            "assert 'torch' not in sys.modules; perception.CooperativeDetector; assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
