"""`boxplan demo --quick` end to end: record, cache, train, evaluate, log replay, report."""

import json
from html.parser import HTMLParser

from boxplan import cli


class _Text(HTMLParser):
    def __init__(self):
        super().__init__()
        self.text: list[str] = []

    def handle_data(self, data):
        self.text.append(data)


def test_demo_quick_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--quick", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    report = out / "report" / "report.html"
    assert f"report: {report}" in printed and report.exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["quick"] is True
    assert 0.0 <= summary["open_loop"]["ol_ols"] <= 1.0 and summary["open_loop"]["ol_frames"] > 0
    # every policy ran its highway-env episode, and the planner's runs made it into the report
    assert all(s["ok"] == 1 and s["failed"] == 0 for s in summary["highway"].values())
    assert {k.split("/")[1] for k in summary["highway"]} == {"planner", "planner-raw", "expert", "idm", "constant-velocity"}
    parser = _Text()
    parser.feed(report.read_text())
    text = " ".join(parser.text)
    assert "refined" in text.lower() and "raw" in text.lower()
    assert (out / "train" / "last.pt").exists() and (out / "cache" / "manifest.json").exists()
