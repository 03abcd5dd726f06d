"""Unit tests of the runner's pure functions (launch/experiment.py), on hand-made
inputs: `python3 -m unittest discover -s launch -p 'test_*.py'` (launch/test.sh runs it).
The runner as a whole is tested on real runs by tests/integration/experiment.rs."""

import json
import tempfile
import unittest
from pathlib import Path

import experiment as ex


def rnd(step, episodes, velocity, ret):
    return {"learner_step": step, "episodes": episodes, "mean_velocity": velocity, "mean_return": ret,
            "success_rate": 0.0, "mean_dense_stage": None}


class Pooling(unittest.TestCase):
    def test_rounds_are_weighted_by_their_episodes(self):
        got = ex.pool([rnd(0, 1, 3.0, 30.0), rnd(1, 3, 1.0, 10.0)])
        self.assertAlmostEqual(got["mean_velocity"], (3.0 + 3 * 1.0) / 4)
        self.assertAlmostEqual(got["mean_return"], (30.0 + 3 * 10.0) / 4)

    def test_a_figure_no_item_has_is_none_and_missing_values_are_left_out(self):
        a = rnd(0, 2, None, 5.0)
        b = rnd(1, 2, 2.0, 7.0)
        got = ex.pool([a, b])
        self.assertIsNone(got["mean_dense_stage"])
        self.assertAlmostEqual(got["mean_velocity"], 2.0)
        self.assertAlmostEqual(got["mean_return"], 6.0)
        self.assertEqual(ex.pool([])["mean_velocity"], None)


class LastTenth(unittest.TestCase):
    def test_only_rounds_from_ninety_percent_of_the_steps_count(self):
        rounds = [rnd(s, 3, float(s), 0.0) for s in range(0, 1001, 50)]
        # One round of 1 episode at the very end pulls less than a 3-episode round.
        rounds.append(rnd(1000, 1, 100.0, 0.0))
        got = ex.last_tenth(rounds, 1000)
        self.assertEqual(got["from_learner_step"], 900)
        self.assertEqual(got["rounds"], 4)  # 900, 950, 1000 and the 1-episode round
        self.assertEqual(got["episodes"], 10)
        self.assertAlmostEqual(got["mean_velocity"], (3 * 900 + 3 * 950 + 3 * 1000 + 100) / 10)

    def test_a_run_with_no_late_round_has_no_figure(self):
        got = ex.last_tenth([rnd(10, 3, 1.0, 1.0)], 1000)
        self.assertEqual((got["rounds"], got["episodes"], got["mean_velocity"]), (0, 0, None))


class KeptCheckpoints(unittest.TestCase):
    def test_complete_checkpoints_only_oldest_first(self):
        with tempfile.TemporaryDirectory() as t:
            d = Path(t)
            for name in ("step-000000002000", "step-000000001000", ".tmp-step-000000003000"):
                (d / name).mkdir()
                (d / name / "manifest.json").write_text(json.dumps({"step": 0}))
            (d / "step-000000004000").mkdir()  # no manifest: not a checkpoint
            (d / "LATEST").write_text("step-000000002000")
            self.assertEqual([p.name for p in ex.kept_checkpoints(d)], ["step-000000001000", "step-000000002000"])
            self.assertEqual(ex.kept_checkpoints(d / "absent"), [])



class Publish(unittest.TestCase):
    def test_a_finished_run_drops_what_its_unfinished_publish_left(self):
        with tempfile.TemporaryDirectory() as tmp:
            out, dest = Path(tmp) / "out", Path(tmp) / "pub"
            runner = ex.Runner({"arms": [{"name": "a", "seeds": [0]}]}, out, Path(tmp) / "bin")
            d = out / "a" / "seed-0"
            (d / "checkpoint" / "step-000000000010").mkdir(parents=True)
            (d / "checkpoint" / "step-000000000010" / "params.safetensors").write_text("p")
            (d / "checkpoint" / "LATEST").write_text("step-000000000010")
            (d / "learner.stats.json").write_text(json.dumps({"learner_steps": 10}))
            (d / "sittings.json").write_text("[]")
            runner.publish(dest)
            t = dest / "a" / "seed-0"
            self.assertTrue((t / "learner.stats.json").is_file())
            self.assertTrue((t / "checkpoint" / "LATEST").is_file())
            (d / "result.json").write_text(json.dumps({"learner_steps": 20}))
            (d / "learner.stats.json").write_text(json.dumps({"learner_steps": 20}))
            runner.publish(dest)
            self.assertTrue((t / "result.json").is_file())
            self.assertFalse((t / "checkpoint").exists())
            self.assertFalse((t / "learner.stats.json").exists())


if __name__ == "__main__":
    unittest.main()
