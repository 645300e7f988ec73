"""``python -m baselines.rl.stopped``: final and mean errors with the leader stopped, against NF."""

from __future__ import annotations

import json

from baselines.rl.stopped import final_errors, main


def test_final_errors_record_every_episode_with_its_mean_error_and_contact():
    rows = final_errors("nf", "triangle", 3, dynamics="kinematic", max_cycles=60)
    assert len(rows["final"]) == len(rows["mean"]) == len(rows["contact"]) == 3
    # from a random start the mean error over an episode exceeds the error it ends with
    assert all(m > f for m, f in zip(rows["mean"], rows["final"]))
    assert rows["collisions"] == sum(rows["contact"])


def test_nf_against_itself_is_ratio_one_and_another_policy_is_measured(tmp_path, capsys):
    out = tmp_path / "stopped.json"
    assert main(["--formation", "wedge", "--episodes", "2", "--dynamics", "kinematic", "--policy", "same=nf",
                 "--policy", "ff=nf+ff_est", "--policy", "still=zero", "--json", str(out)]) == 0
    results = json.loads(out.read_text())["results"]["wedge"]
    assert results["same"]["mean_ratio_without_contact"] == 1.0
    assert results["same"]["largest_difference_to_nf"] == 0.0
    # with the leader at rest the relayed gate (eq. R5') keeps every feedforward shut, however the
    # followers below the first approach their goals: nf+ff_est is NF, episode for episode
    assert results["ff"]["mean"] == results["nf"]["mean"] and results["ff"]["final"] == results["nf"]["final"]
    assert results["still"]["mean"] != results["nf"]["mean"]  # another policy is measured, not NF again
    assert "| wedge | ff |" in capsys.readouterr().out
