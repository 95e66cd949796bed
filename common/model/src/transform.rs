//! Turning and zooming whole scenes: the trainer's augmentation and the evaluator's
//! invariance probe (how a model trained at one site fares on a site whose roads run
//! another way) apply the same rigid transform.

use crate::batch::HostBatch;

/// The largest zoom of the trainer's `rotate-scale` augmentation (and the inverse, the
/// smallest).
pub const ZOOM: f32 = 1.25;

/// One scene's transform: turned by `angle` (radians, counter-clockwise) and zoomed by
/// `scale` about the mean last observed position of its real agents.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneTransform {
    pub angle: f32,
    pub scale: f32,
}

/// Turns and zooms every scene of a host batch and its ground truth by its own
/// [`SceneTransform`], about the mean last observed position of its real agents:
/// positions, velocities, accelerations and future positions alike.
pub fn transform_scenes(
    host: &mut HostBatch,
    truth: &mut [f32],
    pred_len: usize,
    transforms: &[SceneTransform],
) {
    let (a, t) = (host.agents, host.obs_len);
    for (b, tr) in transforms.iter().enumerate().take(host.scenes) {
        let (sin, cos) = tr.angle.sin_cos();
        let (sin, cos) = (sin * tr.scale, cos * tr.scale);
        let rot = |x: f32, y: f32| (cos * x - sin * y, sin * x + cos * y);
        let (mut cx, mut cy, mut n) = (0.0f32, 0.0f32, 0.0f32);
        for ai in 0..a {
            if host.mask[b * a + ai] > 0.0 {
                let i = ((b * a + ai) * t + t - 1) * 2;
                cx += host.obs_xy[i];
                cy += host.obs_xy[i + 1];
                n += 1.0;
            }
        }
        let (cx, cy) = if n > 0.0 {
            (cx / n, cy / n)
        } else {
            (0.0, 0.0)
        };
        for ai in 0..a {
            if host.mask[b * a + ai] == 0.0 {
                continue;
            }
            for ti in 0..t {
                let i = ((b * a + ai) * t + ti) * 2;
                let (x, y) = rot(host.obs_xy[i] - cx, host.obs_xy[i + 1] - cy);
                host.obs_xy[i] = x + cx;
                host.obs_xy[i + 1] = y + cy;
                let m = ((b * a + ai) * t + ti) * 4;
                for off in [0, 2] {
                    let (x, y) = rot(host.obs_motion[m + off], host.obs_motion[m + off + 1]);
                    host.obs_motion[m + off] = x;
                    host.obs_motion[m + off + 1] = y;
                }
            }
            for s in 0..pred_len {
                let i = ((b * a + ai) * pred_len + s) * 2;
                let (x, y) = rot(truth[i] - cx, truth[i + 1] - cy);
                truth[i] = x + cx;
                truth[i + 1] = y + cy;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One scene of two walkers, two observed frames and one future one each.
    fn two_walkers() -> (HostBatch, Vec<f32>) {
        let host = HostBatch {
            scenes: 1,
            agents: 2,
            obs_len: 2,
            obs_xy: vec![0.0, 0.0, 1.0, 0.0, 5.0, 5.0, 5.0, 6.0],
            obs_motion: vec![
                10.0, 0.0, 0.0, 0.0, 10.0, 0.0, 1.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 10.0, 0.0, 2.0,
            ],
            class: vec![0, 0],
            size: vec![1.0; 4],
            phase: vec![0, 0],
            mask: vec![1.0, 1.0],
            noise_keys: vec![0],
        };
        (host, vec![2.0, 0.0, 5.0, 7.0])
    }

    /// Rotating a scene keeps its shape: pairwise distances, speeds and the distance
    /// of every future point to the last observed position are unchanged.
    #[test]
    fn rotation_is_rigid() {
        let (mut host, mut truth) = two_walkers();
        let before = (host.clone(), truth.clone());
        let turn = SceneTransform {
            angle: 1.0,
            scale: 1.0,
        };
        transform_scenes(&mut host, &mut truth, 1, &[turn]);
        let d = |p: &[f32], i: usize, j: usize| {
            ((p[2 * i] - p[2 * j]).powi(2) + (p[2 * i + 1] - p[2 * j + 1]).powi(2)).sqrt()
        };
        assert!((d(&host.obs_xy, 1, 3) - d(&before.0.obs_xy, 1, 3)).abs() < 1e-5);
        let speed = |m: &[f32], r: usize| (m[4 * r].powi(2) + m[4 * r + 1].powi(2)).sqrt();
        for r in 0..4 {
            assert!((speed(&host.obs_motion, r) - speed(&before.0.obs_motion, r)).abs() < 1e-5);
        }
        let to_future = |xy: &[f32], f: &[f32], ag: usize| {
            let i = (ag * 2 + 1) * 2;
            ((xy[i] - f[2 * ag]).powi(2) + (xy[i + 1] - f[2 * ag + 1]).powi(2)).sqrt()
        };
        for ag in 0..2 {
            let (a, b) = (
                to_future(&host.obs_xy, &truth, ag),
                to_future(&before.0.obs_xy, &before.1, ag),
            );
            assert!((a - b).abs() < 1e-5);
        }
        assert!(
            (host.obs_xy[2] - before.0.obs_xy[2]).abs() > 0.1,
            "it did rotate"
        );
    }

    /// A zoom by 2 without a turn doubles every offset from the centre (the mean last
    /// observed position), every velocity and acceleration, and every future offset.
    #[test]
    fn zoom_scales_about_the_centre() {
        let (mut host, mut truth) = two_walkers();
        let before = (host.clone(), truth.clone());
        let zoom = SceneTransform {
            angle: 0.0,
            scale: 2.0,
        };
        transform_scenes(&mut host, &mut truth, 1, &[zoom]);
        // Centre: the last observed positions (1,0) and (5,6) → (3,3).
        let c = [3.0f32, 3.0];
        for (got, was) in host.obs_xy.chunks(2).zip(before.0.obs_xy.chunks(2)) {
            for d in 0..2 {
                assert!(
                    (got[d] - c[d] - 2.0 * (was[d] - c[d])).abs() < 1e-5,
                    "{got:?} {was:?}"
                );
            }
        }
        for (got, was) in truth.chunks(2).zip(before.1.chunks(2)) {
            for d in 0..2 {
                assert!((got[d] - c[d] - 2.0 * (was[d] - c[d])).abs() < 1e-5);
            }
        }
        for (got, was) in host.obs_motion.iter().zip(&before.0.obs_motion) {
            assert!((got - 2.0 * was).abs() < 1e-5);
        }
        assert_eq!(host.size, before.0.size, "sizes are kept");
    }
}
