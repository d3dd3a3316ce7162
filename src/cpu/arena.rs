//! Where the CPU executor keeps the encoder's intermediate feature maps: one arena, each map at
//! an offset chosen by its lifetime, so maps that are never alive at the same time share memory.
//!
//! With a buffer of its own for each of the paper encoder's feature maps the activations take
//! ≈ 210 MB, and every op writes into memory last touched one prediction earlier, long out of every
//! cache. Packed by lifetime they take a fraction of that (the unit test prints both), and an op's
//! output lands in memory that an op a few steps earlier used.
//!
//! Only buffers that the encoder alone touches are placed here; the plan's inputs and outputs
//! (BEV, road map, `c`, the FiLM condition terms) and everything the denoiser reads keep their own
//! memory.

use crate::plan::{BufId, Extent, Op, Plan};

/// Offsets are multiples of this many floats (one cache line).
const ALIGN: usize = 16;

/// Per buffer, its offset in the arena (`None`: it has memory of its own), and the arena's size.
#[derive(Clone, Debug)]
pub struct Placement {
    pub offsets: Vec<Option<usize>>,
    pub len: usize,
}

/// Per buffer, the first and last encoder op that touches it, for buffers only encoder ops touch
/// and that are not one of the plan's handles.
fn lifetimes(plan: &Plan) -> Vec<Option<(usize, usize)>> {
    let mut life: Vec<Option<(usize, usize)>> = vec![None; plan.buffers.len()];
    let mut pinned = vec![false; plan.buffers.len()];
    for id in [Some(plan.bev), Some(plan.road_map), Some(plan.cond), Some(plan.sample), plan.eps, Some(plan.trajectories)]
        .into_iter()
        .chain([plan.film.as_ref().map(|f| f.cond), plan.mtp.as_ref().map(|m| m.logits)])
        .flatten()
    {
        pinned[id] = true;
    }
    let touched = |op: &Op| {
        let mut ids = plan.reads(op);
        ids.push(op.output());
        ids
    };
    for op in plan.step.iter().chain(&plan.finish) {
        for id in touched(op) {
            pinned[id] = true;
        }
    }
    for (i, op) in plan.encoder.iter().enumerate() {
        for id in touched(op) {
            let l = life[id].get_or_insert((i, i));
            l.1 = i;
        }
    }
    for (id, l) in life.iter_mut().enumerate() {
        if pinned[id] || plan.buffers[id].extent != Extent::Fixed {
            *l = None;
        }
    }
    life
}

/// Greedy placement, largest buffer first, each at the lowest offset where it overlaps no placed
/// buffer whose lifetime overlaps its own (lifetimes are inclusive, so an op's output never
/// shares memory with any of its inputs).
pub fn place_encoder(plan: &Plan) -> Placement {
    let life = lifetimes(plan);
    let mut order: Vec<BufId> = (0..plan.buffers.len()).filter(|&id| life[id].is_some()).collect();
    order.sort_by_key(|&id| (std::cmp::Reverse(plan.buffers[id].len), id));
    let mut offsets = vec![None; plan.buffers.len()];
    let mut placed: Vec<(usize, usize, (usize, usize))> = Vec::new(); // (offset, len, lifetime)
    let mut len = 0;
    for id in order {
        let (a, b) = life[id].expect("filtered");
        let size = plan.buffers[id].len.div_ceil(ALIGN) * ALIGN;
        let mut busy: Vec<(usize, usize)> = placed.iter().filter(|p| p.2 .0 <= b && a <= p.2 .1).map(|p| (p.0, p.0 + p.1)).collect();
        busy.sort_unstable();
        let mut at = 0;
        for (start, end) in busy {
            if start >= at + size {
                break;
            }
            at = at.max(end);
        }
        offsets[id] = Some(at);
        placed.push((at, size, (a, b)));
        len = len.max(at + size);
    }
    Placement { offsets, len }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::WeightSource;
    use crate::{model, ModelConfig};

    #[test]
    fn buffers_alive_together_never_share_memory() {
        for preset in ["compact", "paper"] {
            let plan = model::build(&ModelConfig::preset(preset).unwrap(), &WeightSource::init(0)).unwrap();
            let pl = place_encoder(&plan);
            let life = lifetimes(&plan);
            let placed: Vec<BufId> = (0..plan.buffers.len()).filter(|&id| pl.offsets[id].is_some()).collect();
            for &x in &placed {
                for &y in &placed {
                    let ((a0, a1), (b0, b1)) = (life[x].unwrap(), life[y].unwrap());
                    if x < y && a0 <= b1 && b0 <= a1 {
                        let (ox, oy) = (pl.offsets[x].unwrap(), pl.offsets[y].unwrap());
                        let disjoint = ox + plan.buffers[x].len <= oy || oy + plan.buffers[y].len <= ox;
                        assert!(disjoint, "{preset}: {} and {} are alive together and overlap", plan.buffers[x].name, plan.buffers[y].name);
                    }
                }
            }
            // No op reads its own output (so the pairwise check above covers each op's inputs
            // against its output), and nothing the denoiser or the caller sees is in the arena.
            for op in &plan.encoder {
                for r in plan.reads(op) {
                    assert!(r != op.output());
                }
            }
            for id in [plan.bev, plan.road_map, plan.cond, plan.sample, plan.trajectories] {
                assert!(pl.offsets[id].is_none(), "{preset}: {} is in the arena", plan.buffers[id].name);
            }
            let own: usize = placed.iter().map(|&id| plan.buffers[id].len).sum();
            println!(
                "{preset}: {} feature maps, {:.1} MB apart, {:.1} MB in the arena",
                placed.len(),
                own as f64 * 4e-6,
                pl.len as f64 * 4e-6
            );
            assert!(pl.len < own, "{preset}: the arena saves nothing");
            assert!(placed.len() > plan.encoder.len() / 2, "{preset}: only {} feature maps placed", placed.len());
        }
    }
}
