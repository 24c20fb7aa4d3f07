"""torchgpe.backend: one dispatch point, its reasons, and every built-in model compiled."""

import math

import pytest
import torch

import torchgpe as tg
from torchgpe import _kernels, backend
from torchgpe.datasets import localisation as loc
from torchgpe.datasets import panda
from torchgpe.datasets import peg_in_hole as pih
from torchgpe.estimation import PriorTerm, WristForceTorqueSensor

F64 = torch.float64
needs_kernels = pytest.mark.skipif(not _kernels.available(), reason="kernels disabled")


@pytest.fixture(scope="module")
def wrist_model():
    return pih.nominal_model(pih.rect_peg())


def _rebuilt(model, **kw):
    args = dict(k1=model.k1, k2=model.k2, environment_pose=model.environment_pose)
    args.update(kw)
    param = args.pop("parameterization", model.parameterization)
    sensor = args.pop("sensor", model.sensor)
    return tg.ContactModel(model.object_geometry, model.environment_geometry, param, sensor,
                           **args)


def test_status_codes_and_constants_are_declared_once():
    c = _kernels.CONSTANTS
    for s in tg.SolverStatus:
        assert c[f"TG_{s.name}"] == int(s)
    from torchgpe.contact import _solver
    from torchgpe.estimation import _lm

    assert _solver._SHRINK_BELOW == c["TG_DOGLEG_SHRINK_BELOW"] == 0.25
    assert _lm.LAMBDA_MAX == c["TG_LM_LAMBDA_MAX"] and _lm.RIDGE == c["TG_LM_RIDGE"]
    fields = [f for f, _ in _kernels.STRUCTS["tg_model_t"]._fields_]
    assert fields[:3] == ["nthreads", "gd_params", "m_i"] and "horizon" in fields


def test_header_parser_reads_structures_and_prototypes():
    text = """
    #define TG_A 3
    #define TG_B 1e-9 /* a comment */
    typedef struct { int64_t n; const double *x, *y; double t; } tg_s_t;
    int64_t tg_f(const tg_s_t *s, int64_t n, double *out);
    """
    constants, structs, sigs = _kernels._parse_header(text)
    assert constants == {"TG_A": 3, "TG_B": 1e-9}
    assert [f for f, _ in structs["tg_s_t"]._fields_] == ["n", "x", "y", "t"]
    restype, argtypes = sigs["tg_f"]
    assert restype is _kernels._i64 and len(argtypes) == 3


@needs_kernels
def test_the_socp_kernel_reports_solver_status():
    from torchgpe.forces._native import kernel_solve

    Q = torch.eye(3, dtype=F64).expand(2, 3, 3).contiguous()
    c = torch.tensor([[1.0, 0.1, 0.0], [1.0, 0.0, 0.2]], dtype=F64)
    tau = torch.full((2,), 1e-3, dtype=F64)
    _, _, _, _, status = kernel_solve(Q, c, tau, max_iter=50, warm_budget=5)
    assert status.tolist() == [int(tg.SolverStatus.CONVERGED)] * 2
    _, _, _, _, status = kernel_solve(Q, c, tau, max_iter=1, warm_budget=5)
    assert status.tolist() == [int(tg.SolverStatus.MAX_ITERATIONS)] * 2


@needs_kernels
def test_select_names_the_path_and_why(wrist_model):
    assert backend.select(wrist_model) == ("compiled",
                                           "every part of the model has a compiled form")
    assert backend.select(wrist_model, task="estimate")[0] == "compiled"
    assert backend.select(wrist_model, backend="torch")[0] == "torch"

    class MySensor(WristForceTorqueSensor):
        def forward(self, point, force_normal, frame_pose):
            return 2 * super().forward(point, force_normal, frame_pose)

    custom = _rebuilt(wrist_model, sensor=MySensor())
    path, reason = backend.select(custom)
    assert path == "torch" and "MySensor overrides forward but not readout" in reason
    with pytest.raises(ValueError, match="MySensor"):
        backend.select(custom, backend="compiled")
    subclass = _rebuilt(wrist_model, sensor=type("Plain", (WristForceTorqueSensor,), {})())
    assert backend.select(subclass)[0] == "compiled"  # a subclass that keeps the maths

    f32 = pih.nominal_model(pih.rect_peg(), dtype=torch.float32)
    path, reason = backend.select(f32)
    assert path == "torch" and "float32" in reason

    def shifted(xi):
        return wrist_model.parameterization(xi)

    user = _rebuilt(wrist_model, parameterization=shifted, num_parameters=3)
    assert backend.select(user)[0] == "compiled"  # the model: any parameterization
    path, reason = backend.select(user, task="estimate")
    assert path == "torch" and "no pose_basis()" in reason
    two = wrist_model.with_terms([PriorTerm(torch.zeros(3, dtype=F64), std=torch.ones(3, dtype=F64))] * 2)
    assert "PriorTerm" in backend.select(two, task="estimate")[1]
    with pytest.raises(ValueError, match="backend"):
        backend.select(wrist_model, backend="fast")
    with pytest.raises(ValueError, match="backend"):
        _rebuilt(wrist_model, backend="gpu")
    with pytest.raises(ValueError, match="task"):
        backend.select(wrist_model, task="forces")


def test_disabled_kernels_are_the_reason(wrist_model, monkeypatch):
    monkeypatch.setattr(_kernels, "_tried", True)
    monkeypatch.setattr(_kernels, "_lib", None)
    monkeypatch.setattr(_kernels, "_reason", "disabled by TORCHGPE_NO_CKERNEL")
    path, reason = backend.select(wrist_model)
    assert path == "torch" and "TORCHGPE_NO_CKERNEL" in reason
    with pytest.raises(ValueError, match="TORCHGPE_NO_CKERNEL"):
        tg.make_estimator(wrist_model, pih.offset_prior()[0], backend="compiled")(
            torch.tensor([[0, 0, 0.1, 1.0, 0, 0, 0]], dtype=F64), torch.zeros(1, 6, dtype=F64))


@needs_kernels
def test_compiled_model_refuses_float32_inputs_when_asked(wrist_model):
    model = _rebuilt(wrist_model, backend="compiled")
    X = torch.zeros(2, 7, dtype=torch.float32)
    with pytest.raises(ValueError, match="float32"):
        model.path(X)


def _agree(model, xi, frames, gamma, calls_key="model_linearize"):
    before = _kernels.calls[calls_key]
    o, J = model.linearize(xi, frames, gamma)
    assert _kernels.calls[calls_key] == before + 1
    model.backend = "torch"
    try:
        o_t, J_t = model.linearize(xi, frames, gamma)
    finally:
        model.backend = "auto"
    assert _kernels.calls[calls_key] == before + 1
    torch.testing.assert_close(J, J_t, rtol=1e-9, atol=1e-12 * float(J_t.abs().max()))
    for a, b in zip(o, o_t):
        if a.is_floating_point():
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11 * max(float(b.abs().max()), 1))


@needs_kernels
@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_joint_torque_model_runs_compiled(gen, scale):
    """Joint torques through the link's readout matrix: the compiled model and estimate
    agree with PyTorch's (the reference), with and without a reading covariance."""
    spec = pih.rect_peg()
    data = panda.generate_panda_datasets(spec, 2, seed=3)
    joint, _ = panda.panda_models(spec, reading_scale=scale)
    xi = data.xi.unsqueeze(-2) + 1e-3 * torch.randn(2, 3, 3, generator=gen, dtype=F64)
    _agree(joint, xi, data.q.unsqueeze(-3), data.gamma.unsqueeze(-3))
    prior, bounds = pih.offset_prior()
    runs = [tg.make_estimator(joint, prior, bounds=bounds, damping_factors=(1.0,), backend=b)(
        data.q, data.gamma, generator=torch.Generator().manual_seed(0)) for b in ("auto", "torch")]
    assert [r.backend for r in runs] == ["compiled", "torch"]
    torch.testing.assert_close(runs[0].xi, runs[1].xi, rtol=0, atol=1e-9)
    assert torch.equal(runs[0].iterations, runs[1].iterations)


@needs_kernels
def test_link_contact_model_runs_compiled(gen):
    spec = loc.PostSpec()
    data = loc.generate_localisation_datasets(spec, 2, seed=0)
    model = loc.localisation_model(spec)
    xi = data.xi.unsqueeze(-2) + 2e-3 * torch.randn(2, 3, 3, generator=gen, dtype=F64)
    _agree(model, xi, data.q.unsqueeze(-3), data.gamma.unsqueeze(-3))
    prior, bounds = loc.post_prior()
    runs = [tg.make_estimator(model, prior, bounds=bounds, damping_factors=(1.0,), backend=b)(
        data.q, data.gamma, generator=torch.Generator().manual_seed(0)) for b in ("auto", "torch")]
    torch.testing.assert_close(runs[0].xi, runs[1].xi, rtol=0, atol=1e-9)
    assert math.isfinite(float(runs[0].cost.sum()))


@needs_kernels
def test_a_readout_that_does_not_match_the_readings_is_named(wrist_model):
    class Wide(WristForceTorqueSensor):  # a readout of 5 rows for 6 readings
        def readout(self, frame_pose):
            pose = self.sensor_pose(frame_pose)
            return pose, torch.zeros(pose.shape[:-1] + (5, 6), dtype=pose.dtype), None

    model = _rebuilt(wrist_model, sensor=Wide())
    assert backend.select(model)[0] == "compiled"  # its own readout: compiled, and checked
    from torchgpe.estimation.model import compiled_steps

    frames = torch.tensor([[0, 0, 0.1, 1.0, 0, 0, 0]], dtype=F64)
    with pytest.raises(ValueError, match="readout matrix"):
        compiled_steps(model, frames, torch.zeros(1, 6, dtype=F64), 1)


def test_the_layout_follows_the_data_flow():
    """The estimation core imports nothing from the applications; their names stay
    importable from torchgpe.estimation (loaded on first use), as the same objects."""
    import subprocess
    import sys

    code = ("import sys, torchgpe; "
            "assert 'torchgpe.applications' not in sys.modules, 'core imported applications'; "
            "from torchgpe.estimation import GaussNewtonTracker; "
            "import torchgpe.applications as a; assert GaussNewtonTracker is a.GaussNewtonTracker")
    subprocess.run([sys.executable, "-c", code], check=True)
    import torchgpe.estimation as est
    with pytest.raises(AttributeError, match="no attribute"):
        est.not_a_name  # noqa: B018


def test_a_missing_optional_dependency_names_its_extra(monkeypatch):
    """An optional part that is not installed raises an ImportError that names the extra
    to install; a module that is not optional is a ValueError."""
    import sys

    from torchgpe._optional import require

    monkeypatch.setitem(sys.modules, "mujoco", None)  # an import of it raises ImportError
    with pytest.raises(ImportError, match=r'torchgpe\[mujoco\]'):
        require("mujoco", "simulating touches")
    with pytest.raises(ValueError, match="not an optional dependency"):
        require("torch", "x")


class WrenchInNmm:
    """A sensor written from scratch (no torchgpe base class): a wrist F/T sensor that
    reports its torques in N mm, given as a linear readout of the wrench."""

    num_measurements = 6
    frame_dim = 7
    units = torch.tensor([1.0, 1.0, 1.0, 1e3, 1e3, 1e3], dtype=F64)

    def frame_pose(self, frames):
        return frames

    def __call__(self, point, force_normal, frames):
        from torchgpe.forces import wrench_map

        pose = frames.unsqueeze(-2).expand(point.shape[:-1] + (7,))
        Pk = wrench_map(point, force_normal, pose)  # (..., m, 6, 3)
        P = Pk.transpose(-3, -2).reshape(Pk.shape[:-3] + (6, 3 * Pk.shape[-3]))
        return self.units.to(P.dtype).unsqueeze(-1) * P

    def readout(self, frames):
        A = torch.diag(self.units.to(frames.dtype)).expand(frames.shape[:-1] + (6, 6))
        return frames, A, None


@needs_kernels
def test_a_sensor_of_your_own_runs_compiled(wrist_model, gen):
    """Dispatch by capability: a user's sensor class with a readout() takes the compiled
    path for the model and the estimate, and agrees with the PyTorch path to 1e-10."""
    model = _rebuilt(wrist_model, sensor=WrenchInNmm())
    assert backend.select(model) == ("compiled", "every part of the model has a compiled form")
    assert backend.select(model, task="estimate")[0] == "compiled"
    data = pih.generate_datasets(pih.rect_peg(), 1, seed=2)
    frames, truth = data.gripper_poses[0], data.xi[0]
    gamma = data.gamma[0] * WrenchInNmm.units
    xi = truth + 1e-3 * torch.randn(3, 3, generator=gen, dtype=F64)
    _agree(model, xi, frames, gamma)
    prior, bounds = pih.offset_prior()
    runs = [tg.make_estimator(model, prior, bounds=bounds, damping_factors=(1.0,), backend=b)(
        frames, gamma, generator=torch.Generator().manual_seed(0)) for b in ("auto", "torch")]
    assert [r.backend for r in runs] == ["compiled", "torch"]
    torch.testing.assert_close(runs[0].xi, runs[1].xi, rtol=0, atol=1e-10)
    assert runs[0].status == tg.SolverStatus.CONVERGED
    assert float((runs[0].xi - truth).abs().max()) < 1e-3
