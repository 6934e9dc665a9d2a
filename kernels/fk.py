"""Forward kinematics along straight-line C-space trajectories (one thread per time step).

Float64 throughout: link positions must match a reference FK to 1e-6 m, and
eight chained transforms in float32 come close to that on a 1 m arm.
"""

import warp as wp


@wp.kernel
def fk_steps(
    c1: wp.array2d(dtype=wp.float64),  # (B, dof) start configurations
    c2: wp.array2d(dtype=wp.float64),  # (B, dof) end configurations
    step_traj: wp.array(dtype=wp.int32),  # (S,) trajectory of each step, index into c1/c2
    step_t: wp.array(dtype=wp.float64),  # (S,) time in [0, 1] of each step
    joint_origin: wp.array(dtype=wp.transformd),  # (dof,) previous joint frame -> joint frame at q = 0
    joint_axis: wp.array(dtype=wp.vec3d),  # (dof,) unit axis in the joint frame
    link_joint: wp.array(dtype=wp.int32),  # (L,) last revolute joint before each link
    link_offset: wp.array(dtype=wp.transformd),  # (L,) joint frame -> link frame
    poses: wp.array2d(dtype=wp.transformd),  # (S, L) out: link frames in the root frame
):
    s = wp.tid()
    b = step_traj[s]
    t = step_t[s]
    T = wp.transform_identity(dtype=wp.float64)
    for j in range(joint_origin.shape[0]):
        q = (wp.float64(1.0) - t) * c1[b, j] + t * c2[b, j]
        R = wp.transformd(wp.vec3d(), wp.quat_from_axis_angle(joint_axis[j], q))
        T = wp.transform_multiply(wp.transform_multiply(T, joint_origin[j]), R)
        for l in range(link_joint.shape[0]):
            if link_joint[l] == j:
                poses[s, l] = wp.transform_multiply(T, link_offset[l])
