"""`condo bench condo` refuses bad options with a message and exit code 2, before any work starts."""

import pytest
from typer.testing import CliRunner

from condo.cli import app


@pytest.mark.parametrize("args, message", [
    (["--budgets", "1,x"], "expected numbers"),
    (["--budgets", "0"], "must be in (0, 10]"),
    (["--sweep", "speed"], "unknown sweep"),
    (["--teachers", "hloc,oracle"], "choose from"),
    (["--teacher-features", "surf"], "--teacher-features: unknown features 'surf'"),
    (["--fractions", "0.1,2"], "must be in (0, 1]"),
    (["--fractions", "ten"], "expected numbers"),
    (["--arch", "resnet"], "unknown arch"),
])
def test_bad_options_exit_2_with_a_message(tmp_path, args, message):
    result = CliRunner().invoke(app, ["bench", "condo", "--work", str(tmp_path), *args])
    assert result.exit_code == 2 and message in result.output
    assert not any(tmp_path.iterdir())  # nothing rendered or trained
