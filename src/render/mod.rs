//! Offscreen relighting of ABTFs (wgpu, with a CPU reference renderer): issue 4. Being written.
