"""Save/restore and pickling of the controller and the estimators (issue 17), and the
estimator's masked push: a loop pickled after step k continues bit for bit."""
import pickle

import numpy as np
import pytest

import diffmpc

LINEAR = {"kind": "linear", "A": [[0.9, 0.2], [-0.1, 0.8]], "B": [[0.0], [0.5]],
          "C": [[1.0, 0.0], [0.3, 1.0]], "D": [[0.1], [0.0]], "x0": [0.3, -0.2],
          "parameters": ["D.0.0", "C.1.0"]}
OBJECTIVE = {"terms": [{"type": "track", "outputs": [0], "reference": [0.4]},
                       {"type": "smooth", "weight": 0.01}]}


def make():
    plant = diffmpc.Plant(LINEAR)
    mpc = diffmpc.Mpc(plant, OBJECTIVE, {"horizon": 4, "solver": "projected_quasi_newton"})
    mpc.set_bounds([-1.0], [1.0], [0.4])
    estimator = diffmpc.Estimator(plant, {"solver": "levenberg_marquardt", "window": 5})
    estimator.set_prior([0.1, 0.3], 1e-3)
    mhe = diffmpc.Mhe(plant, {"window": 3})
    mhe.set_arrival_prior([0.0, 0.0], [0.1])
    return mpc, estimator, mhe


def step(objects, carry, t):
    mpc, estimator, mhe = objects
    x_hat, theta, u_prev = carry
    u, _ = mpc.solve(x_hat, theta, u_prev)
    y = np.array([0.2 + 0.05 * np.sin(t), 0.1 * np.cos(t)])
    valid = [True, t % 3 != 1]
    y_read = np.where(valid, y, np.nan)
    estimator.push_masked(x_hat, u, y_read, valid)
    theta, _ = estimator.estimate(theta)
    mhe.push(u, y_read, valid)
    x_hat, _, _ = mhe.estimate(theta)
    trace = np.concatenate([u, theta, x_hat, mpc.plan.ravel(), mpc.loss_history,
                            estimator.loss_history, mhe.loss_history])
    return (x_hat, theta, u), trace.view(np.uint64)


def test_a_pickled_loop_continues_bit_for_bit():
    start = (np.zeros(2), np.array([0.1, 0.3]), np.zeros(1))
    objects, carry = make(), start
    uninterrupted = []
    for t in range(8):
        carry, trace = step(objects, carry, t)
        uninterrupted.append(trace)
    objects, carry = make(), start
    for t in range(4):
        carry, _ = step(objects, carry, t)
    revived = pickle.loads(pickle.dumps(objects))
    for obj in objects:
        obj.close()
    assert [type(o) for o in revived] == [diffmpc.Mpc, diffmpc.Estimator, diffmpc.Mhe]
    for t in range(4, 8):
        carry, trace = step(revived, carry, t)
        np.testing.assert_array_equal(trace, uninterrupted[t], err_msg=f"step {t}")


def test_save_and_restore_round_trip_and_refuse_bad_blobs():
    mpc, estimator, mhe = make()
    step((mpc, estimator, mhe), (np.zeros(2), np.array([0.1, 0.3]), np.zeros(1)), 0)
    fresh_mpc, fresh_estimator, fresh_mhe = make()
    blob = mpc.save()
    assert blob[:8] == b"DMPCSNAP"
    before = fresh_mpc.save()
    for bad, needle in [(blob[:-1], "truncated"), (b"", "not a diffmpc snapshot"),
                        (blob[:30] + bytes([blob[30] ^ 4]) + blob[31:], "corrupted"),
                        (estimator.save(), "foreign")]:
        with pytest.raises(diffmpc.DiffmpcError) as info:
            fresh_mpc.restore(bad)
        assert info.value.status == diffmpc.Status.ERROR_INVALID_ARGUMENT
        assert needle in str(info.value)
    assert fresh_mpc.save() == before
    fresh_mpc.restore(blob)
    assert fresh_mpc.save() == blob
    fresh_estimator.restore(estimator.save())
    assert len(fresh_estimator) == 1
    fresh_mhe.restore(mhe.save())
    np.testing.assert_array_equal(fresh_mhe.window_start(), mhe.window_start())


def test_objects_that_cannot_be_made_again_refuse_to_pickle():
    plant = diffmpc.Plant(LINEAR)

    def term(y, u):
        return float(np.sum(u ** 2)), np.zeros_like(y), 2 * u

    mpc = diffmpc.Mpc(plant, OBJECTIVE, custom_terms=[(term, 1.0)])
    with pytest.raises(TypeError, match="custom terms"):
        pickle.dumps(mpc)


def test_a_nan_in_a_valid_reading_is_refused_by_the_masked_push():
    estimator = diffmpc.Estimator(diffmpc.Plant(LINEAR))
    with pytest.raises(diffmpc.DiffmpcError) as info:
        estimator.push_masked([0.0, 0.0], [0.1], [np.nan, 0.0], [True, True])
    assert info.value.status == diffmpc.Status.ERROR_NON_FINITE
    estimator.push_masked([0.0, 0.0], [0.1], [np.nan, 0.0], [False, True])
    assert len(estimator) == 1


def test_carried_adam_moments_travel_with_a_pickled_controller():
    """``warm_start_moments``: the moments are part of the controller's state, so a controller
    pickled after step 3 continues the same Adam run; a restarted one takes another path."""
    plant = diffmpc.Plant(LINEAR)

    def controller(carry):
        return diffmpc.Mpc(plant, OBJECTIVE, {"horizon": 3, "max_iterations": 4,
                                              "tolerance": 0.0, "warm_start_moments": carry})

    def run(mpc, steps, u):
        applied = []
        for t in steps:
            u, _ = mpc.solve(np.array([0.3, -0.2]) + 0.01 * t, [0.1, 0.3], u)
            applied.append(u.copy())
        return applied, u

    whole, _ = run(controller(True), range(6), np.zeros(1))
    first = controller(True)
    head, u = run(first, range(3), np.zeros(1))
    revived = pickle.loads(pickle.dumps(first))
    first.close()
    tail, _ = run(revived, range(3, 6), u)
    np.testing.assert_array_equal(np.array(head + tail), np.array(whole))
    restarted, _ = run(controller(False), range(6), np.zeros(1))
    assert np.max(np.abs(np.array(restarted[1:]) - np.array(whole[1:]))) > 1e-4
