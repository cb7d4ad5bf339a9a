"""`run --memory GB`: the memory a run plans for, on a machine it shares."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenes" / "demo"


@pytest.mark.parametrize(("extra", "fusion"), [
    (["--memory", "16"], "9.6"),  # fusion's 60 % of what the run may take, not of the machine's
    (["--memory", "16", "--fusion-memory", "4"], "4.0"),  # the stage's own option wins
    ([], None),  # neither: reconstruct takes its share of the machine's
])  # fmt: skip
def test_the_memory_given_to_run_is_fusions_budget(tmp_path, monkeypatch, extra, fusion):
    import debris_twin.cli.main as cli

    calls = []
    monkeypatch.setattr(cli, "main", lambda argv: calls.append(list(argv)) or 0)
    args = cli.build_parser().parse_args(["run", str(DEMO / "images"), "-o", str(tmp_path / "w"), "--truth-labels",
                                          str(DEMO / "truth" / "labels"), "--no-render", *extra])  # fmt: skip
    assert args.func(args) == 0
    reconstruct = calls[0]
    assert reconstruct[0] == "reconstruct"
    given = reconstruct[reconstruct.index("--fusion-memory") + 1] if "--fusion-memory" in reconstruct else None
    assert given == fusion and reconstruct.count("--fusion-memory") <= 1


@pytest.mark.parametrize("value", ["0", "-3", "nan", "lots"])
def test_a_memory_that_is_no_amount_is_one_line_and_exit_2(tmp_path, capsys, value):
    from debris_twin.cli.main import main

    with pytest.raises(SystemExit) as stopped:
        main(["run", str(DEMO / "images"), "-o", str(tmp_path / "w"), "--memory", value])
    err = capsys.readouterr().err.strip().splitlines()
    assert stopped.value.code == 2 and f"argument --memory: {value!r} is not a positive number of GB" in err[-1]
    assert not (tmp_path / "w").exists()
