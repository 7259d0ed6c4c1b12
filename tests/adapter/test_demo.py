from adapter.demo import main


def test_demo_runs_on_the_real_stereo_pair(capsys, tmp_path):
    assert main(["--checkpoint", str(tmp_path / "none.pt")]) == 0
    out = capsys.readouterr().out
    assert "NO CHECKPOINT" in out
    assert "middle_mcp" in out and "summary: 2 views" in out
    assert "error vs STB labels: left" in out
