"""The error-code table covers every controller error and warning code the SDK knows, gives one
line per code, and docs/xarm.md carries the table as errors_xarm.py generates it."""
from pathlib import Path

from cell.drivers import errors_xarm as E


def test_every_sdk_code_has_an_entry_with_the_sdks_title():
    from xarm.core.config.x_code import ControllerErrorCodeMap, ControllerWarnCodeMap
    for sdk, ours in ((ControllerErrorCodeMap, E.ERRORS), (ControllerWarnCodeMap, E.WARNINGS)):
        codes = {k for k in sdk if isinstance(k, int)}
        assert codes == set(ours), codes ^ set(ours)
        for k in codes:
            assert ours[k].title == sdk[k]["en"]["title"]
            assert ours[k].clear in (E.SOFTWARE, E.OPERATOR) and ours[k].action


def test_one_line_each_and_unknown_codes_are_conservative():
    for c in list(E.ERRORS) + [99]:
        line = E.describe(c)
        assert "\n" not in line and line.startswith(f"xArm error C{c} (")
    assert E.error(99).needs_operator                                   # unknown: a person looks first
    assert E.error(1).needs_operator and E.error(31).needs_operator and E.error(35).needs_operator
    assert not E.error(24).needs_operator and not E.error(60).needs_operator
    assert E.describe_warning(11).startswith("xArm warning W11 (Current controller cache is full)")


def test_docs_carry_the_generated_table():
    doc = (Path(__file__).parents[2] / "docs" / "xarm.md").read_text()
    assert E.markdown_table() in doc, "regenerate: python -c 'from cell.drivers.errors_xarm import markdown_table; print(markdown_table())'"
