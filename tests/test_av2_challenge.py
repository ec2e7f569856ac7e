"""The AV2 4D occupancy challenge JSON: reading, streamed submissions, scoring and corrupt files."""

import json

import numpy as np
import pytest

from uno.eval import av2_challenge as ch


def challenge_doc(rays, horizon="3s"):
    return {"queries": [{"horizon": horizon, "rays": rays}]}


def dump(path, doc):
    path.write_text(json.dumps(doc))
    return path


def random_frame(rng, n_steps=5, n_rays=40):
    """Per-step [n, 7] annotated rays from one origin per step, all inside the near field."""
    steps = []
    for _ in range(n_steps):
        origin = np.repeat(rng.uniform([-3, -3, 0], [3, 3, 1.5], (1, 3)), n_rays, axis=0)
        u = rng.normal(size=(n_rays, 3))
        u[:, 2] *= 0.01  # nearly horizontal, like LiDAR rays, so depths of 5-41 m stay in the near field
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        steps.append(np.concatenate([origin, u, rng.uniform(5, 40, (n_rays, 1))], axis=1))
    return steps


def test_read_hand_written_query_file(tmp_path):
    rays = {"log_a": {"315": [[[0, 0, 1.5, 1, 0, 0]], [[0.5, 0, 1.5, 0, 1, 0], [0.5, 0, 1.5, 0, -1, 0]]]}}
    out = ch.read_rays(dump(tmp_path / "q.json", challenge_doc(rays)))
    steps = out["3s"]["log_a"]["315"]
    assert [s.shape for s in steps] == [(1, 6), (2, 6)]
    np.testing.assert_array_equal(steps[1][1], [0.5, 0, 1.5, 0, -1, 0])


def test_step_labels():
    assert [ch.step_label("3s", t, 5) for t in range(5)] == ["0.6s", "1.2s", "1.8s", "2.4s", "3.0s"]
    assert ch.step_label("1s", 0, 5) == "0.2s"


def test_submission_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    frames = {("log_a", "1"): random_frame(rng), ("log_a", "2"): random_frame(rng),
              ("log_b", "7"): random_frame(rng, n_steps=3)}
    with ch.SubmissionWriter(tmp_path / "sub.json", decimals=6) as w:
        for (log, frame), steps in frames.items():
            w.write(log, frame, steps)
    back = ch.read_rays(tmp_path / "sub.json")["3s"]
    assert set(back) == {"log_a", "log_b"} and set(back["log_a"]) == {"1", "2"}
    for (log, frame), steps in frames.items():
        for a, b in zip(steps, back[log][frame]):
            np.testing.assert_allclose(b, a, atol=5e-7)


def test_submission_is_streamed_frame_by_frame(tmp_path):
    rng = np.random.default_rng(2)
    w = ch.SubmissionWriter(tmp_path / "sub.json")
    sizes = []
    for i in range(3):
        w.write("log", str(i), random_frame(rng))
        sizes.append(w.partial.stat().st_size)
    assert not (tmp_path / "sub.json").exists()
    assert sizes[0] > 1000 and sizes[1] > 1.8 * sizes[0] and sizes[2] > 1.4 * sizes[1]
    w.close()
    assert not w.partial.exists()
    assert len(json.loads((tmp_path / "sub.json").read_text())["queries"][0]["rays"]["log"]) == 3


def test_empty_submission_is_valid_json(tmp_path):
    ch.SubmissionWriter(tmp_path / "sub.json").close()
    assert json.loads((tmp_path / "sub.json").read_text()) == challenge_doc({})


def test_writer_rejects_reopened_logs_duplicates_and_bad_rays(tmp_path):
    rng = np.random.default_rng(3)
    w = ch.SubmissionWriter(tmp_path / "sub.json")
    w.write("a", "1", random_frame(rng))
    with pytest.raises(ValueError, match="'frame_id'.*already written"):
        w.write("a", "1", random_frame(rng))
    w.write("b", "1", random_frame(rng))
    with pytest.raises(ValueError, match="'log_id'.*together"):
        w.write("a", "2", random_frame(rng))
    with pytest.raises(ValueError, match=r"'steps' \[0\].*\[n, 7\]"):
        w.write("b", "2", [np.zeros((4, 6))])
    w.abort()
    assert not w.partial.exists()


def test_failed_writer_leaves_no_file(tmp_path):
    with pytest.raises(RuntimeError):
        with ch.SubmissionWriter(tmp_path / "sub.json") as w:
            w.write("a", "1", random_frame(np.random.default_rng(4)))
            raise RuntimeError("model crashed")
    assert list(tmp_path.iterdir()) == []


def test_write_submission_answers_every_query(tmp_path):
    rng = np.random.default_rng(5)
    ann = {log: {frame: [s.tolist() for s in random_frame(rng)]} for log, frame in (("a", "1"), ("b", "9"))}
    queries = {log: {f: [[r[:6] for r in s] for s in steps] for f, steps in frames.items()}
               for log, frames in ann.items()}
    q = dump(tmp_path / "q.json", challenge_doc(queries))
    ch.write_submission(q, tmp_path / "sub.json", lambda log, frame, steps: [np.full(len(s), 12.5) for s in steps])
    sub = ch.read_rays(tmp_path / "sub.json")["3s"]
    for log, frames in queries.items():
        for f, steps in frames.items():
            for s_q, s_p in zip(steps, sub[log][f]):
                np.testing.assert_allclose(s_p[:, :6], np.asarray(s_q), atol=1e-4)
                assert (s_p[:, 6] == 12.5).all()


def test_score_hand_checked(tmp_path):
    # One frame, one step: rays +x and +y from the origin, GT 10 m and 20 m, predicted 11 m and 20 m.
    gt = [[[0, 0, 0, 1, 0, 0, 10.0], [0, 0, 0, 0, 1, 0, 20.0]]]
    pd = [[[0, 0, 0, 1, 0, 0, 11.0], [0, 0, 0, 0, 1, 0, 20.0]]]
    ann = dump(tmp_path / "ann.json", challenge_doc({"a": {"1": gt}}, horizon="0.6s"))
    sub = dump(tmp_path / "sub.json", challenge_doc({"a": {"1": pd}}, horizon="0.6s"))
    for mode in ("evalkit", "4d-occ"):
        s = ch.score_submission(ann, sub, mode=mode)["0.6s"]
        assert s["average"] == pytest.approx({"L1": 0.5, "AbsRel": 0.05, "CD": 0.5, "NFCD": 0.5, "frames": 1})
        assert s["per_horizon"]["0.6s"]["frames"] == 1
        assert s["annotation"] == str(ann) and s["mode"] == mode


def test_score_perfect_and_offset_submissions(tmp_path):
    rng = np.random.default_rng(6)
    gt = {"a": {"1": random_frame(rng), "2": random_frame(rng)}, "b": {"3": random_frame(rng)}}
    ann = dump(tmp_path / "ann.json", challenge_doc({lg: {f: [s.tolist() for s in st] for f, st in fr.items()}
                                                     for lg, fr in gt.items()}))
    with ch.SubmissionWriter(tmp_path / "perfect.json", decimals=12) as w:
        for log, frames in gt.items():
            for f, steps in frames.items():
                w.write(log, f, steps)
    perfect = ch.score_submission(ann, tmp_path / "perfect.json")["3s"]
    assert perfect["average"]["frames"] == 15
    assert all(perfect["average"][k] < 1e-9 for k in ("L1", "AbsRel", "CD", "NFCD"))
    assert set(perfect["per_horizon"]) == {"0.6s", "1.2s", "1.8s", "2.4s", "3.0s"}

    with ch.SubmissionWriter(tmp_path / "offset.json", decimals=12) as w:
        for log, frames in gt.items():
            for f, steps in frames.items():
                w.write(log, f, [np.concatenate([s[:, :6], s[:, 6:] + 1.0], axis=1) for s in steps])
    for mode in ("evalkit", "4d-occ"):
        off = ch.score_submission(ann, tmp_path / "offset.json", mode=mode)["3s"]
        expected_absrel = np.mean([np.mean(1.0 / s[:, 6]) for fr in gt.values() for st in fr.values() for s in st])
        assert off["average"]["L1"] == pytest.approx(1.0)
        assert off["average"]["AbsRel"] == pytest.approx(expected_absrel)


def test_4docc_scores_a_submission_with_other_rays(tmp_path):
    gt = [[[0, 0, 0, 1, 0, 0, 10.0], [0, 0, 0, 0, 1, 0, 20.0]]]
    # Three predicted rays, none along the GT ones; the nearest in direction carry 12 m (to +x) and 19 m (+y).
    pd = [[[0, 0, 0, 0.8, 0.6, 0, 12.0], [0, 0, 0, 0.6, 0.8, 0, 19.0], [0, 0, 0, -1, 0, 0, 5.0]]]
    ann = dump(tmp_path / "ann.json", challenge_doc({"a": {"1": gt}}))
    sub = dump(tmp_path / "sub.json", challenge_doc({"a": {"1": pd}}))
    s = ch.score_submission(ann, sub, mode="4d-occ")["3s"]
    assert s["average"]["L1"] == pytest.approx(1.5)
    assert s["average"]["AbsRel"] == pytest.approx((0.2 + 0.05) / 2)
    with pytest.raises(ValueError, match="3 rays, the annotation 2"):
        ch.score_submission(ann, sub, mode="evalkit")


def test_corrupt_and_truncated_files_name_the_file(tmp_path):
    good = json.dumps(challenge_doc({"a": {"1": [[[0, 0, 0, 1, 0, 0, 5.0]]]}}))
    truncated = tmp_path / "truncated.json"
    truncated.write_text(good[: len(good) // 2])
    with pytest.raises(ValueError, match="truncated.json: not valid JSON"):
        ch.read_rays(truncated)
    garbage = tmp_path / "garbage.json"
    garbage.write_bytes(b"\x00\xffnot json")
    with pytest.raises(ValueError, match="garbage.json: not valid JSON"):
        ch.read_rays(garbage)
    no_queries = dump(tmp_path / "noq.json", {"rays": {}})
    with pytest.raises(ValueError, match="noq.json: expected an object with a non-empty list 'queries'"):
        ch.read_rays(no_queries)
    bad_row = dump(tmp_path / "row.json", challenge_doc({"a": {"1": [[[0, 0, 0, 1, 0]]]}}))
    with pytest.raises(ValueError, match="row.json: log 'a' frame '1' step 0: rays must be lists of 6 or 7"):
        ch.read_rays(bad_row)
    ragged = dump(tmp_path / "ragged.json", challenge_doc({"a": {"1": [[[0, 0, 0, 1, 0, 0], [0, 0]]]}}))
    with pytest.raises(ValueError, match="ragged.json: log 'a' frame '1' step 0"):
        ch.read_rays(ragged)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        ch.read_rays(tmp_path / "missing.json")


def test_score_errors_name_the_file_and_frame(tmp_path):
    gt = [[[0, 0, 0, 1, 0, 0, 10.0]]]
    ann = dump(tmp_path / "ann.json", challenge_doc({"a": {"1": gt, "2": gt}}))
    sub = dump(tmp_path / "sub.json", challenge_doc({"a": {"1": gt}}))
    with pytest.raises(ValueError, match="sub.json: log 'a' frame '2': missing"):
        ch.score_submission(ann, sub)
    other = dump(tmp_path / "other.json", challenge_doc({"a": {"1": gt, "2": gt}}, horizon="1s"))
    with pytest.raises(ValueError, match="other.json: no entry for horizon '3s'"):
        ch.score_submission(ann, other)
    no_depth = dump(tmp_path / "nodepth.json", challenge_doc({"a": {"1": [[[0, 0, 0, 1, 0, 0]]], "2": gt}}))
    with pytest.raises(ValueError, match="nodepth.json: log 'a' frame '1' step 0: rays need a depth"):
        ch.score_submission(ann, no_depth)
    with pytest.raises(ValueError, match="'mode'"):
        ch.score_submission(ann, sub, mode="chamfer")
