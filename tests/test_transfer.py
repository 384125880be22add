"""The transfer record (``body.events``, ``evaluation.transfer``) on a scripted fall against a hand computation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.body import contacts, events, falls
from fallmace.evaluation import transfer
from fallmace.model.abstract import FallState, Transition

DT, MASS, G = 0.001, 1.0, 10.0
NAMES = ("r_toe", "hands", "head")


def _scripted_log():
    """100 steps of 1 ms: the hands land at step 10 (t = 11 ms after the step), the head at step 50. The whole body
    carries m g except 100 N more at steps 12-16 (5 steps of 0.1 N s: one 20 ms window of 0.5 N s) and 200 N more at
    steps 55-56 (0.4 N s). The projected state's dtheta1 is the step index, so each slot shows when it was taken."""
    extra = np.zeros(100)
    extra[12:17], extra[55:57] = 100.0, 200.0
    new = np.zeros(100, bool)
    new[[10, 50]] = True
    part = np.where(np.arange(100) < 50, 1, 2)
    meter, log = contacts.meter_init(2, DT), events.log_init()
    w = contacts.window_steps(DT)
    for k in range(100):
        forces = jnp.asarray([MASS * G + extra[k], 0.0, 0.0])
        meter = contacts.meter_update(meter, forces, MASS, G, DT)
        z = jnp.float32(0.0)
        state = FallState(c1=jnp.int32(part[k]), theta1=z, dtheta1=jnp.float32(k), r1=z + 0.1, dr1=z, t=jnp.float32((k + 1) * DT))
        log = events.log_update(log, jnp.bool_(new[k]), jnp.int32(part[k]), jnp.float32((k + 1) * DT), meter.ring.sum(), state, w)
    return log


def test_contact_log_equals_the_hand_computation():
    log = _scripted_log()
    assert int(log.n) == 2
    np.testing.assert_array_equal(np.asarray(log.part[:3]), [1, 2, -1])
    np.testing.assert_allclose(np.asarray(log.time[:2]), [0.011, 0.051], atol=1e-7)
    np.testing.assert_allclose(np.asarray(log.impulse[:2]), [0.5, 0.4], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(log.at_touch.dtheta1[:2]), [10, 50])  # the touch step
    np.testing.assert_array_equal(np.asarray(log.settled.dtheta1[:2]), [30, 70])  # 20 ms later
    assert int(log.settled.c1[2]) == -1


def test_transfer_rows_pair_planned_and_measured_contacts():
    """A policy that planned the hands (0.3 N s at 10 ms, stop there) and got the hands (0.5 N s at 11 ms) and then the
    head: one matched row with the hand-computed errors, one unplanned measured row, and the stop not as predicted."""
    log = jax.tree.map(lambda x: np.asarray(x)[None], _scripted_log())
    pred = events.prediction_init()
    after = FallState(c1=jnp.int32(1), theta1=jnp.float32(-2.0), dtheta1=jnp.float32(0.5), r1=jnp.float32(0.1),
                      dr1=jnp.float32(0.0), t=jnp.float32(0.010))
    tr = Transition(impulse=jnp.float32(0.3), landed=jnp.bool_(True), done=jnp.bool_(True), stopped=jnp.bool_(True),
                    failed=jnp.bool_(False), feasible=jnp.bool_(True), reasons=jnp.int32(0))
    pred = events.predict(pred, jnp.bool_(True), jnp.int32(0), jnp.int32(1), after, tr, after, jnp.zeros(3))
    pred = jax.tree.map(lambda x: np.asarray(x)[None], pred)
    summary = falls.FallSummary(max_window_impulse=np.array([0.5]), part_window_impulse=np.zeros((1, 4)),
                                first_touch=np.zeros((1, 4)), touching0=np.zeros((1, 4), bool), peak_accel_g=np.ones(1),
                                max_torso_pitch=np.array([1.5]), max_torso_tilt=np.array([1.5]), log=log,
                                prediction=pred)
    rows = transfer.transfer_rows(NAMES, ["one_foot"], np.array([0]), np.array([6.0]), {"policy": summary})
    assert len(rows) == 2
    first, second = rows
    assert (first["predicted_part"], first["measured_part"], first["part_match"]) == ("hands", "hands", True)
    assert first["time_error_s"] == pytest.approx(0.001, abs=1e-6)
    assert (first["predicted_impulse"], first["measured_impulse"]) == (pytest.approx(0.3), pytest.approx(0.5, abs=1e-5))
    assert first["measured_dtheta1"] == 30 and first["predicted_end"] == "stops" and first["measured_end"] == "goes on"
    assert not first["stopped_as_predicted"]
    assert (second["predicted_part"], second["measured_part"], second["measured_end"]) == ("", "head", "stops")
    s = transfer.transfer_summary(rows)["policy"]["all"]
    assert s["planned_contacts"] == 1 and s["part_match"] == 1.0 and s["stopped_as_predicted"] == 0.0
    assert s["impulse_ratio"] == pytest.approx(0.5 / 0.3, rel=1e-4)
    assert "| policy | all | 1 | 100% |" in "\n".join(transfer.markdown(transfer.transfer_summary(rows)))


def test_targets_are_judged_from_the_measured_means():
    """The targets table: a policy 60% below Unplanned and below DP meets the impulse target, one 30% below does not;
    the head target needs 40%; a tumble where Unplanned has none fails; each 2017 case needs policy < DP < Unplanned."""
    from fallmace.evaluation.full_body_report import targets

    def block(p, ft, tumbles_ft):
        return {"mean_max_impulse": {"unplanned": 1.0, "dp": 0.8, "policy": p, "finetuned": ft},
                "mean_head_peak_g": {"unplanned": 10.0, "dp": 9.0, "policy": 5.0, "finetuned": 7.0},
                "tumbles": {"unplanned": 0, "dp": 0, "policy": 0, "finetuned": tumbles_ft}, "n_falls": 24}

    table = [{"stance": "one_foot", "push_N": 6.0, "controller": c, "max_impulse": j}
             for c, j in (("unplanned", 1.2), ("dp", 1.0), ("policy", 0.5), ("finetuned", 1.1))]
    summary = {"controllers": ["unplanned", "dp", "policy", "finetuned"], "sweep": {"all": block(0.4, 0.7, 1)},
               "table1": table}
    met = {(t["target"].split(":")[0], t["target"].split(": ")[1].split(" ")[1], t["controller"]): t["met"]
           for t in targets(summary)}  # (set or case, the target's second word, controller)
    assert met[("sweep", "max", "policy")] and not met[("sweep", "max", "finetuned")]
    assert met[("sweep", "head", "policy")] and not met[("sweep", "head", "finetuned")]
    assert met[("sweep", "tumbles", "policy")] and not met[("sweep", "tumbles", "finetuned")]
    assert met[("one_foot 6 N", "below", "policy")] and not met[("one_foot 6 N", "below", "finetuned")]
