"""
Contact forces from a measurement
=================================

Predict a force/torque measurement for two touching bodies, then recover the
contact forces from a noisy measurement with ContactForceLayer.

A held object made of two feet (a compound of two boxes) rests on a floor slab. The contact
features come from growth_distance, the measurement map from wrench_map (MuJoCo's sensor
convention), and the forces from the low-level SOCP (eq. 10).

    python examples/demo_contact_forces.py
"""

import matplotlib.pyplot as plt
import torch

import torchgpe as tg


def main():
    dtype = torch.float64
    gen = torch.Generator().manual_seed(0)
    feet = tg.SupportCompound([
        tg.SupportGeometry(tg.SupportGeometry.box([0.02, 0.02, 0.02], p=20.0).vertices
                           + torch.tensor([dx, 0.0, 0.0], dtype=dtype), 20.0, center="centroid")
        for dx in (-0.06, 0.06)])
    floor = tg.SupportGeometry.box([0.5, 0.5, 0.05], p=20.0)
    q = tg.axis_angle_to_quaternion(torch.tensor([0.0, 0.02, 0.0], dtype=dtype))
    pose_obj = torch.cat((torch.tensor([0.0, 0.0, 0.0724], dtype=dtype), q))
    pose_floor = tg.identity_pose(dtype=dtype)

    res = tg.growth_distance(feet, pose_obj, floor, pose_floor)  # (2,): one per foot
    print("growth factors per foot:", res.sigma.tolist(), "converged:", res.converged.tolist())
    sensor = tg.pose_compose(pose_obj, torch.tensor([0.0, 0.0, 0.15, 1.0, 0.0, 0.0, 0.0],
                                                    dtype=dtype))
    # the floor pushes the object along -normal (normal points from the object to the floor)
    P = tg.wrench_map(res.point, -res.normal, sensor)  # (2, 6, 3)
    P = torch.cat(P.unbind(0), dim=-1)  # (6, 6): [f_foot1, f_foot2] -> reading
    # equal x-shear on both feet: an internal squeeze along x is only weakly observable
    # (through the slight tilt) by one force/torque sensor, so noise lands mostly there
    f_true = torch.tensor([5.0, 0.4, -0.3, 3.0, 0.4, 0.2], dtype=dtype)
    reading = P @ f_true
    print("predicted force/torque reading (N, N m):", [round(v, 4) for v in reading.tolist()])

    noisy = reading + 1e-3 * torch.randn(6, generator=gen, dtype=dtype)  # ~0.1 % noise
    layer = tg.ContactForceLayer(2, 6, friction=0.5)
    w = torch.zeros(2, dtype=dtype)  # both feet touch: no complementarity penalty
    with torch.no_grad():
        f_hat = layer(P, noisy, w)
    torch.set_printoptions(precision=4, sci_mode=False)
    print("true contact forces  [f_n, f_t1, f_t2] x 2:", f_true)
    print("recovered from noise [f_n, f_t1, f_t2] x 2:", f_hat)
    net = lambda f: f.reshape(2, 3).sum(0)  # noqa: E731  (both feet share the tangents here)
    print("measurement residual:", float((noisy - P @ f_hat).norm()))
    print("normal forces: true", f_true[0::3].tolist(), "recovered",
          [round(v, 4) for v in f_hat[0::3].tolist()])
    print("net contact force error:", float((net(f_hat) - net(f_true)).norm()))
    print("note: opposite x-shears on the two feet (an internal squeeze) barely change the "
          "wrench,\n      so one force/torque sensor resolves their split only weakly.")

    labels = [f"{c}, foot {k + 1}" for k in range(2) for c in ("f_n", "f_t1", "f_t2")]
    at = torch.arange(6, dtype=dtype)
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.bar(at - 0.2, f_true, 0.4, label="true")
    ax.bar(at + 0.2, f_hat, 0.4, label="recovered from the noisy reading")
    ax.set_xticks(at.tolist(), labels, fontsize=8)
    ax.set_ylabel("force (N)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    plt.show()


if __name__ == "__main__":
    main()
