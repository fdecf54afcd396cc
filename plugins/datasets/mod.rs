//! Datasets (SPEC §2): each returns train / validation / test splits in stream order.
use cuqds_contract::Dataset;

cuqds_contract::registry!(pub static DATASETS: "dataset", dyn Dataset = [
    synthetic,
    argoverse1,
    argoverse2,
    eth_ucy,
]);

/// Parsing, splitting and assembling helpers shared by the file-based loaders.
pub mod loader;

/// Coordinate frame of samples (SPEC §2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Frame {
    /// Translate so the last observed position is the origin.
    #[default]
    Agent,
    /// Also rotate so the last observed heading points along +x.
    AgentRotated,
    /// Keep world coordinates.
    World,
}

impl Frame {
    /// Transform one sample's history, future and neighbour histories in place.
    /// `obs_len` points of `history` are observed; the anchor is the last of them.
    pub fn apply(
        self,
        obs_len: usize,
        history: &mut [f64],
        future: &mut [f64],
        neighbours: &mut [f64],
    ) {
        if self == Frame::World || obs_len == 0 {
            return;
        }
        let d = cuqds_contract::D;
        let (ox, oy) = (history[(obs_len - 1) * d], history[(obs_len - 1) * d + 1]);
        let (s, c) = if self == Frame::AgentRotated && obs_len >= 2 {
            let (px, py) = (history[(obs_len - 2) * d], history[(obs_len - 2) * d + 1]);
            let (dx, dy) = (ox - px, oy - py);
            if dx == 0.0 && dy == 0.0 {
                (0.0, 1.0)
            } else {
                (-dy.atan2(dx)).sin_cos()
            }
        } else {
            (0.0, 1.0)
        };
        for buf in [history, future, neighbours] {
            for p in buf.chunks_exact_mut(d) {
                let (x, y) = (p[0] - ox, p[1] - oy);
                p[0] = c * x - s * y;
                p[1] = s * x + c * y;
            }
        }
    }
}
