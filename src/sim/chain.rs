//! Reduced coordinates of a rapier multibody chain whose joints each free one axis: read and set them.

use rapier2d::prelude::*;

/// A multibody of `N` links hanging off a fixed root, each joint a slide or a hinge, so the
/// state is `N` coordinates (metres along x or radians counter-clockwise) and their rates.
pub(crate) struct Chain<const N: usize> {
    /// Handle of the first joint, which names the whole multibody.
    joint: MultibodyJointHandle,
    links: [RigidBodyHandle; N],
}

impl<const N: usize> Chain<N> {
    /// Joins `links` one after another below `root` by `joints`, with rapier's default joint
    /// damping removed: gymnasium's classic-control tasks are frictionless.
    pub(crate) fn build(
        world: &mut PhysicsWorld,
        root: RigidBodyHandle,
        links: [RigidBodyHandle; N],
        joints: [GenericJoint; N],
    ) -> Chain<N> {
        assert!(N > 0, "a chain has at least one link");
        let mut parent = root;
        let mut first = None;
        for (link, joint) in links.iter().zip(joints) {
            let handle = world
                .multibody_joints
                .insert(parent, *link, joint, true)
                .expect("a chain of new bodies forms a tree");
            first.get_or_insert(handle);
            parent = *link;
        }
        let chain = Chain {
            joint: first.expect("the chain has a first joint"),
            links,
        };
        if let Some((multibody, _)) = world.multibody_joints.get_mut(chain.joint) {
            multibody.damping_mut().fill(0.0);
        }
        chain
    }

    /// The links' bodies, in the order they were joined.
    pub(crate) fn links(&self) -> &[RigidBodyHandle; N] {
        &self.links
    }

    /// Each joint's `[coordinate, rate]`, in the order the links were joined. Hinge
    /// coordinates accumulate whole turns.
    pub(crate) fn coordinates(&self, world: &PhysicsWorld) -> [[f32; 2]; N] {
        let joints = &world.multibody_joints;
        let mut out = [[0.0; 2]; N];
        let Some((multibody, _)) = joints.get(self.joint) else {
            return out;
        };
        let velocity = multibody.generalized_velocity();
        for (slot, link) in out.iter_mut().zip(&self.links) {
            if let Some((dof, value)) = joints
                .rigid_body_link(*link)
                .and_then(|l| link_dof(multibody, l.id))
            {
                *slot = [value, velocity[dof]];
            }
        }
        out
    }

    /// Puts every joint at `[coordinate, rate]` and moves the bodies there.
    pub(crate) fn set_coordinates(&self, world: &mut PhysicsWorld, state: [[f32; 2]; N]) {
        let joints = &mut world.multibody_joints;
        let ids: [Option<usize>; N] =
            std::array::from_fn(|i| joints.rigid_body_link(self.links[i]).map(|l| l.id));
        let Some((multibody, _)) = joints.get_mut(self.joint) else {
            return;
        };
        let mut displacement = vec![0.0; multibody.ndofs()];
        let mut velocity = vec![0.0; multibody.ndofs()];
        for (id, [value, rate]) in ids.into_iter().zip(state) {
            if let Some((dof, now)) = id.and_then(|id| link_dof(multibody, id)) {
                displacement[dof] = value - now;
                velocity[dof] = rate;
            }
        }
        multibody.apply_displacements(&displacement);
        multibody
            .generalized_velocity_mut()
            .copy_from_slice(&velocity);
        multibody.forward_kinematics(&world.bodies, false);
        multibody.update_rigid_bodies(&mut world.bodies, false);
    }
}

/// Index of a one-dof link's coordinate in the multibody, and its current value.
pub(super) fn link_dof(multibody: &Multibody, link: usize) -> Option<(usize, f32)> {
    let link = multibody.link(link)?;
    let coords = link.joint.coords();
    // A slide along x keeps its coordinate first; a hinge keeps its angle after the two
    // translations.
    let value = if link.joint.data.locked_axes.contains(JointAxesMask::LIN_X) {
        coords[2]
    } else {
        coords[0]
    };
    Some((link.assembly_id(), value))
}
