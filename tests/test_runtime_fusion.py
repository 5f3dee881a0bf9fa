from __future__ import annotations

import numpy as np
import pytest

from tactedge.errors import ConfigError
from tactedge.runtime.classifier import Prediction
from tactedge.runtime.fusion import DecisionFusion

NAMES = ("a", "b", "c")
STRIDE = 75


def _pred(probs: list[float], seq_end: int, *, label: str | None = "") -> Prediction:
    p = np.asarray(probs, np.float32)
    if label is None:
        return Prediction(None, -1, 0.0, np.zeros(0, np.float32), seq_end * 1333, 1.5, 0.0,
                          seq_end)
    k = int(np.argmax(p))
    return Prediction(NAMES[k], k, float(p[k]), p, seq_end * 1333, 2.0 + seq_end * 1e-3, 0.7,
                      seq_end)


def _geo(*ps: list[float]) -> np.ndarray:  # type: ignore[type-arg]
    g = np.prod(np.asarray(ps, np.float64), axis=0) ** (1.0 / len(ps))
    return g / g.sum()  # type: ignore[no-any-return]


def test_n1_is_identity() -> None:
    fusion = DecisionFusion(1, STRIDE, NAMES)
    seq = [[0.6, 0.3, 0.1], [0.1, 0.1, 0.8], [0.2, 0.5, 0.3]]
    for i, p in enumerate(seq):
        pred = _pred(p, 999 + i * STRIDE)
        assert fusion.update(pred) is pred
        assert fusion.fused == 1


def test_mean_of_log_probabilities_over_last_n() -> None:
    fusion = DecisionFusion(2, STRIDE, NAMES)
    seq = [[0.6, 0.3, 0.1], [0.2, 0.5, 0.3], [0.1, 0.2, 0.7]]
    outs = [fusion.update(_pred(p, 999 + i * STRIDE)) for i, p in enumerate(seq)]
    assert fusion.fused == 2
    np.testing.assert_allclose(outs[0].probabilities, seq[0], rtol=1e-6)
    np.testing.assert_allclose(outs[1].probabilities, _geo(seq[0], seq[1]), rtol=1e-5)
    # a window of 2: the first window has left the history
    np.testing.assert_allclose(outs[2].probabilities, _geo(seq[1], seq[2]), rtol=1e-5)
    exp = _geo(seq[1], seq[2])
    assert outs[2].index == int(np.argmax(exp)) == 2 and outs[2].label == "c"
    assert outs[2].confidence == pytest.approx(float(exp.max()), rel=1e-5)
    # timing and identity of the newest window are kept
    assert outs[2].seq_end == 999 + 2 * STRIDE and outs[2].t_end == (999 + 2 * STRIDE) * 1333
    assert outs[2].latency_ms == pytest.approx(2.0 + (999 + 2 * STRIDE) * 1e-3)
    assert outs[2].inference_ms == 0.7


def test_log_probabilities_not_probabilities() -> None:
    # The average of probabilities would pick "a" (0.49 vs 0.31); one window all but
    # rules "a" out, and the product rule follows it.
    p1, p2 = [0.98, 0.01, 0.01], [0.001, 0.6, 0.399]
    fusion = DecisionFusion(3, STRIDE, NAMES)
    fusion.update(_pred(p1, 999))
    out = fusion.update(_pred(p2, 999 + STRIDE))
    assert int(np.argmax(np.add(p1, p2))) == 0
    assert out.label == "b" and out.index == 1
    np.testing.assert_allclose(out.probabilities, _geo(p1, p2), rtol=1e-5)


def test_fused_label_may_be_a_class_no_window_picked() -> None:
    p1, p2 = [0.55, 0.0001, 0.4499], [0.0001, 0.55, 0.4499]
    fusion = DecisionFusion(2, STRIDE, NAMES)
    fusion.update(_pred(p1, 999))
    out = fusion.update(_pred(p2, 999 + STRIDE))
    assert out.label == "c" and out.index == 2


def test_zero_probability_does_not_poison_the_episode() -> None:
    fusion = DecisionFusion(3, STRIDE, NAMES)
    fusion.update(_pred([1.0, 0.0, 0.0], 999))
    out = fusion.update(_pred([0.0, 1.0, 0.0], 999 + STRIDE))
    out = fusion.update(_pred([0.0, 0.9, 0.1], 999 + 2 * STRIDE))
    assert np.isfinite(out.probabilities).all()
    assert out.label == "b" and abs(float(out.probabilities.sum()) - 1.0) < 1e-5


def test_no_contact_ends_the_episode_and_passes_through() -> None:
    fusion = DecisionFusion(3, STRIDE, NAMES)
    fusion.update(_pred([0.1, 0.1, 0.8], 999))
    fusion.update(_pred([0.1, 0.1, 0.8], 999 + STRIDE))
    idle = _pred([], 999 + 2 * STRIDE, label=None)
    assert fusion.update(idle) is idle and fusion.fused == 0
    after = _pred([0.8, 0.1, 0.1], 999 + 3 * STRIDE)
    assert fusion.update(after) is after and fusion.fused == 1
    assert fusion.episodes == 2


@pytest.mark.parametrize("step", [STRIDE + 1, 2 * STRIDE, STRIDE - 1, -500])
def test_a_sequence_gap_starts_a_new_episode(step: int) -> None:
    fusion = DecisionFusion(3, STRIDE, NAMES)
    fusion.update(_pred([0.1, 0.1, 0.8], 5000))
    fusion.update(_pred([0.1, 0.1, 0.8], 5000 + STRIDE))
    nxt = _pred([0.8, 0.1, 0.1], 5000 + STRIDE + step)
    assert fusion.update(nxt) is nxt and fusion.fused == 1
    # and the episode after the gap fuses from there on
    out = fusion.update(_pred([0.1, 0.8, 0.1], 5000 + 2 * STRIDE + step))
    assert fusion.fused == 2
    np.testing.assert_allclose(out.probabilities, _geo([0.8, 0.1, 0.1], [0.1, 0.8, 0.1]),
                               rtol=1e-5)


def test_device_time_going_back_starts_a_new_episode() -> None:
    fusion = DecisionFusion(3, STRIDE, NAMES)
    first = _pred([0.1, 0.1, 0.8], 999)
    fusion.update(first)
    # sequence numbers line up but the device clock restarted: a reset
    reset = Prediction("a", 0, 0.8, np.asarray([0.8, 0.1, 0.1], np.float32), 10, 1.0, 0.5,
                       999 + STRIDE)
    assert fusion.update(reset) is reset and fusion.fused == 1


def test_other_model_predictions_are_not_fused() -> None:
    fusion = DecisionFusion(3, STRIDE, NAMES)
    fusion.update(_pred([0.1, 0.1, 0.8], 999))
    other = Prediction("x", 1, 0.9, np.asarray([0.1, 0.9], np.float32), 2000 * 1333, 1.0,
                       0.5, 999 + STRIDE)
    assert fusion.update(other) is other and fusion.mismatched == 1
    fusion.set_classes(("w", "x"))
    nxt = Prediction("x", 1, 0.9, np.asarray([0.1, 0.9], np.float32), 3000 * 1333, 1.0, 0.5,
                     999 + 2 * STRIDE)
    assert fusion.update(nxt) is nxt and fusion.mismatched == 1 and fusion.fused == 1


def test_another_model_digest_starts_a_new_episode() -> None:
    from dataclasses import replace

    fusion = DecisionFusion(3, STRIDE, NAMES)
    fusion.update(replace(_pred([0.1, 0.1, 0.8], 999), model="aaaa"))
    same = replace(_pred([0.1, 0.2, 0.7], 999 + STRIDE), model="aaaa")
    assert fusion.update(same) is not same and fusion.fused == 2
    other = replace(_pred([0.8, 0.1, 0.1], 999 + 2 * STRIDE), model="bbbb")
    assert fusion.update(other) is other and fusion.fused == 1


def test_reset_forgets() -> None:
    fusion = DecisionFusion(3, STRIDE, NAMES)
    fusion.update(_pred([0.1, 0.1, 0.8], 999))
    fusion.reset()
    nxt = _pred([0.8, 0.1, 0.1], 999 + STRIDE)
    assert fusion.update(nxt) is nxt


@pytest.mark.parametrize("n, stride", [(0, 75), (3, 0), (True, 75), (2.5, 75)])
def test_bad_parameters_are_refused(n: object, stride: int) -> None:
    with pytest.raises(ConfigError):
        DecisionFusion(n, stride, NAMES)  # type: ignore[arg-type]


def test_no_class_names_refused() -> None:
    with pytest.raises(ConfigError):
        DecisionFusion(3, 75, ())


def test_public_names() -> None:
    import tactedge
    import tactedge.runtime

    assert tactedge.DecisionFusion is DecisionFusion
    assert tactedge.runtime.DecisionFusion is DecisionFusion


def test_on_a_live_stream_with_lost_frames() -> None:
    """The shipped model on a faulty simulated skin: every fused decision is the
    product rule over exactly the windows of its episode since the last reset."""
    from tactedge.runtime.bundle import default_model_path
    from tactedge.runtime.classifier import Classifier
    from tactedge.sources.sim import SimSource

    clf = Classifier.load(default_model_path())
    stride = 75
    fusion = DecisionFusion(3, stride, clf.class_names)
    raw: list[Prediction] = []
    fused_counts: list[int] = []
    gaps_seen = idle_seen = 0
    with SimSource(material=5, seed=3, speed=None, faults="drop:0.004") as skin:
        stream = clf.stream(skin, stride, emit_no_contact=True)
        for pred in stream:
            out = fusion.update(pred)
            if pred.label is None:
                idle_seen += 1
                assert out is pred and fusion.fused == 0
                raw.clear()
            else:
                if raw and pred.seq_end - raw[-1].seq_end != stride:
                    gaps_seen += 1
                    raw.clear()
                raw.append(pred)
                want = min(len(raw), 3)
                assert fusion.fused == want
                exp = np.exp(np.mean([np.log(p.probabilities.astype(np.float64))
                                      for p in raw[-want:]], axis=0))
                exp /= exp.sum()
                np.testing.assert_allclose(out.probabilities, exp, rtol=1e-3, atol=1e-6)
                assert out.label == clf.class_names[int(np.argmax(exp))]
                assert out.seq_end == pred.seq_end and out.t_end == pred.t_end
                fused_counts.append(fusion.fused)
            if stream.stats.frames > 750 * 12:
                break
    assert idle_seen > 0 and stream.stats.gaps > 0
    assert 3 in fused_counts and fused_counts.count(1) >= 2
