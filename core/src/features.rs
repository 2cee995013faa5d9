//! The feature map φ of docs/method.md §5: binary blocks over the image state, with lost bits.
//!
//! - Distance block: the offset `(ugv_x − cx, ugv_y − cy)`, divided by the half image height
//!   (so both axes are in the same pixels), clipped to ±`distance_range` and binned on a
//!   `distance_bins` × `distance_bins` grid, one-hot; then one lost bit.
//! - Radius block: `(ra_a − ra_i) / ra_i`, clipped to ±`radius_range` and binned into
//!   `radius_bins` bins, one-hot; then one lost bit.
//!
//! φ = [distance block | radius block]. A task owns the blocks its layout can see (eq. 6):
//! fixed-altitude the distance block, climb and descend the radius block, combined both; the
//! entries of a block a task does not own are zero.
//!
//! The default bins (7 × 7 over ±0.4, ≈ 21 px wide; 9 over ±0.3, ≈ 6 px at `ra_i` = 90 px) are
//! chosen so that a good pilot's errors (tens of pixels, a few pixels of radius) spread over
//! several bins: coarser bins put every competent trajectory in the centre bin and leave the
//! learner nothing to match.

use serde::{Deserialize, Serialize};

use crate::task::{StateVariable, Task};

/// The bins of φ; every setting has a documented default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureConfig {
    /// Bins per axis of the distance grid (7).
    pub distance_bins: usize,
    /// Half-width of the distance grid, in half image heights (0.4, i.e. ±72 px).
    pub distance_range: f64,
    /// Bins of the radius block (9).
    pub radius_bins: usize,
    /// Half-width of the radius bins, as a fraction of `ra_i` (0.3).
    pub radius_range: f64,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        FeatureConfig { distance_bins: 7, distance_range: 0.4, radius_bins: 9, radius_range: 0.3 }
    }
}

/// One block of φ.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Block {
    /// The image offset between the UAV's centre and the UGVs' centre of mass.
    Distance,
    /// The relative error of the group's image radius.
    Radius,
}

impl Block {
    /// Both blocks, in φ's order.
    pub const ALL: [Block; 2] = [Block::Distance, Block::Radius];

    /// The blocks a task owns (eq. 6).
    pub fn owned_by(task: Task) -> &'static [Block] {
        match task {
            Task::FixedAltitude => &[Block::Distance],
            Task::Climb | Task::Descend => &[Block::Radius],
            Task::Combined => &[Block::Distance, Block::Radius],
        }
    }

    /// The block's name (`distance`, `radius`).
    pub fn name(self) -> &'static str {
        match self {
            Block::Distance => "distance",
            Block::Radius => "radius",
        }
    }
}

/// φ for one feature configuration and image size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureMap {
    config: FeatureConfig,
    half_height: f64,
}

impl FeatureMap {
    /// The map for `config` over images `image_height` pixels high.
    pub fn new(config: FeatureConfig, image_height: f64) -> FeatureMap {
        FeatureMap { config, half_height: image_height / 2.0 }
    }

    /// The configuration.
    pub fn config(&self) -> &FeatureConfig {
        &self.config
    }

    /// Number of entries of φ.
    pub fn dimension(&self) -> usize {
        self.block_length(Block::Distance) + self.block_length(Block::Radius)
    }

    /// Entries of one block, its lost bit included.
    pub fn block_length(&self, block: Block) -> usize {
        match block {
            Block::Distance => self.config.distance_bins * self.config.distance_bins + 1,
            Block::Radius => self.config.radius_bins + 1,
        }
    }

    /// The index range of a block in φ.
    pub fn block_range(&self, block: Block) -> std::ops::Range<usize> {
        match block {
            Block::Distance => 0..self.block_length(Block::Distance),
            Block::Radius => {
                let start = self.block_length(Block::Distance);
                start..start + self.block_length(Block::Radius)
            }
        }
    }

    /// The lost bits of the blocks `task` owns (the last entry of each): where φ records that
    /// a UGV left the view.
    pub fn lost_entries(&self, task: Task) -> impl Iterator<Item = usize> + '_ {
        Block::owned_by(task).iter().map(|block| self.block_range(*block).end - 1)
    }

    /// Describe the blocks, for `GET /tasks` and the docs.
    pub fn describe(&self) -> Vec<BlockDescription> {
        Block::ALL
            .iter()
            .map(|block| BlockDescription {
                name: block.name(),
                start: self.block_range(*block).start,
                length: self.block_length(*block),
                bins: match block {
                    Block::Distance => [self.config.distance_bins, self.config.distance_bins],
                    Block::Radius => [self.config.radius_bins, 1],
                },
                range: match block {
                    Block::Distance => self.config.distance_range,
                    Block::Radius => self.config.radius_range,
                },
            })
            .collect()
    }

    fn bin(value: f64, range: f64, bins: usize) -> usize {
        let clipped = value.clamp(-range, range);
        let position = ((clipped + range) / (2.0 * range) * bins as f64) as usize;
        position.min(bins - 1)
    }

    /// Write φ of a state in `task`'s layout into `out` (length [`FeatureMap::dimension`]);
    /// `lost` selects the absorbing lost state instead.
    pub fn write(&self, task: Task, state: &[f64], lost: bool, out: &mut [f64]) {
        out.fill(0.0);
        let layout = task.state_layout();
        let value = |variable: StateVariable| {
            layout.iter().position(|v| *v == variable).map_or(0.0, |index| state[index])
        };
        if lost {
            for entry in self.lost_entries(task) {
                out[entry] = 1.0;
            }
            return;
        }
        for &block in Block::owned_by(task) {
            let range = self.block_range(block);
            match block {
                Block::Distance => {
                    let bins = self.config.distance_bins;
                    let reach = self.config.distance_range;
                    let dx =
                        (value(StateVariable::UgvX) - value(StateVariable::Cx)) / self.half_height;
                    let dy =
                        (value(StateVariable::UgvY) - value(StateVariable::Cy)) / self.half_height;
                    let cell = Self::bin(dy, reach, bins) * bins + Self::bin(dx, reach, bins);
                    out[range.start + cell] = 1.0;
                }
                Block::Radius => {
                    let ideal = value(StateVariable::RadiusIdeal).max(1e-9);
                    let relative = (value(StateVariable::RadiusActual) - ideal) / ideal;
                    let bin =
                        Self::bin(relative, self.config.radius_range, self.config.radius_bins);
                    out[range.start + bin] = 1.0;
                }
            }
        }
    }
}

/// What `GET /tasks` says about a feature block.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BlockDescription {
    /// `distance` or `radius`.
    pub name: &'static str,
    /// First index in φ.
    pub start: usize,
    /// Entries, lost bit included (the last one).
    pub length: usize,
    /// Bins per axis (rows, columns; the radius block has one column).
    pub bins: [usize; 2],
    /// Half-width of the binned range (half image heights, or fractions of `ra_i`).
    pub range: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map() -> FeatureMap {
        FeatureMap::new(FeatureConfig::default(), 360.0)
    }

    #[test]
    fn blocks_are_one_hot_with_their_lost_bits() {
        let map = map();
        assert_eq!(map.dimension(), 50 + 10);
        let mut phi = vec![0.0; map.dimension()];
        // Centred and at the ideal radius: the middle cells.
        map.write(Task::Combined, &[320.0, 180.0, 320.0, 180.0, 90.0, 90.0], false, &mut phi);
        assert_eq!(phi.iter().sum::<f64>(), 2.0);
        assert_eq!(phi[3 * 7 + 3], 1.0);
        assert_eq!(phi[50 + 4], 1.0);
        // Far off to the right and below, group much too big: clipped to the corner bins.
        map.write(Task::Combined, &[320.0, 180.0, 600.0, 350.0, 90.0, 200.0], false, &mut phi);
        assert_eq!(phi[6 * 7 + 6], 1.0);
        assert_eq!(phi[50 + 8], 1.0);
        // 30 px left of centre (−0.167 half heights): bin 2 of 7 over ±0.4.
        map.write(Task::FixedAltitude, &[320.0, 180.0, 290.0, 180.0], false, &mut phi);
        assert_eq!(phi[3 * 7 + 2], 1.0);
        assert_eq!(phi[50..].iter().sum::<f64>(), 0.0, "fixed-altitude owns no radius block");
        map.write(Task::Combined, &[0.0; 6], true, &mut phi);
        assert_eq!((phi[49], phi[59], phi.iter().sum::<f64>()), (1.0, 1.0, 2.0));
    }

    #[test]
    fn sub_task_masks_follow_equation_six() {
        let map = map();
        let mut phi = vec![0.0; map.dimension()];
        map.write(Task::Climb, &[90.0, 80.0], false, &mut phi);
        assert_eq!(phi[..50].iter().sum::<f64>(), 0.0);
        assert_eq!(phi[50..].iter().sum::<f64>(), 1.0);
        map.write(Task::Descend, &[90.0, 80.0], true, &mut phi);
        assert_eq!((phi[49], phi[59]), (0.0, 1.0));
    }
}
