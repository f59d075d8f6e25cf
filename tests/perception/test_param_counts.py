from perception.evaluation.param_counts import PAPER_TABLE_1, main, parameter_table


def test_paper_opv2v_parameter_counts_match_table_1(capsys):
    rows = parameter_table("paper-opv2v")
    assert [name for _, name, _, _ in rows] == [name for _, name, _ in PAPER_TABLE_1]
    for label, _, count, paper in rows:
        assert round(count / 1e6, 2) == paper, (label, count)
    assert main([]) == 0
    assert "NO" not in capsys.readouterr().out
