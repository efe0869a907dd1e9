import re

import sb3_pnf


def test_version_is_semver():
    assert re.fullmatch(r"\d+\.\d+\.\d+", sb3_pnf.__version__)
