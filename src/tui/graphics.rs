//! Terminal graphics for the station's images (capture thumbnail, golden /
//! sample / difference views).
//!
//! Every terminal with colour shows half blocks (`▀`, two pixels per cell),
//! which is what the snapshot tests pin and what the station falls back to.
//! Terminals with a graphics protocol (sixel, kitty, iTerm2) show the same
//! images as real pixels through `ratatui-image`: at start the station asks
//! the terminal what it supports ([`Graphics::detect`], before any key is
//! read, because the answer arrives on standard input), and the operator
//! can force a choice with `ABTF_TUI_GRAPHICS=auto|halfblocks|sixel|kitty|iterm2`
//! (tmux, for instance, often answers for itself rather than for the
//! terminal it runs in).
//!
//! Encoding a sixel or kitty image costs far more than drawing half blocks,
//! so each image slot keeps its encoded protocol and re-encodes only when
//! the image (by content hash) or the area changes; the UI redraws every
//! tick and must not re-encode every tick.

use super::app::Thumb;
use super::ui::HalfBlocks;
use image::{DynamicImage, RgbImage};
use ratatui::Frame;
use ratatui::layout::Rect;
use ratatui_image::picker::{Picker, ProtocolType};
use ratatui_image::protocol::StatefulProtocol;
use ratatui_image::{FilterType, Resize, StatefulImage};
use std::collections::HashMap;
use std::hash::{Hash, Hasher};

/// The environment variable that forces a graphics mode.
pub const GRAPHICS_ENV: &str = "ABTF_TUI_GRAPHICS";

/// How the station draws images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GraphicsMode {
    /// Ask the terminal; half blocks when it has no graphics protocol.
    Auto,
    Halfblocks,
    Sixel,
    Kitty,
    Iterm2,
}

impl GraphicsMode {
    /// Parse a mode name (case-insensitive).
    pub fn parse(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "" | "auto" => Ok(Self::Auto),
            "halfblocks" | "half-blocks" | "blocks" => Ok(Self::Halfblocks),
            "sixel" => Ok(Self::Sixel),
            "kitty" => Ok(Self::Kitty),
            "iterm2" | "iterm" => Ok(Self::Iterm2),
            other => Err(format!(
                "{GRAPHICS_ENV}={other:?} is not a graphics mode (expected auto, halfblocks, sixel, kitty or iterm2)"
            )),
        }
    }

    /// The mode from [`GRAPHICS_ENV`]; unset is [`GraphicsMode::Auto`].
    pub fn from_env() -> Result<Self, String> {
        match std::env::var(GRAPHICS_ENV) {
            Ok(v) => Self::parse(&v),
            Err(_) => Ok(Self::Auto),
        }
    }
}

/// How long the start-up query waits for the terminal's answer.
pub const QUERY_TIMEOUT_MS: i32 = 500;

/// Which image on screen; each keeps its own encoded protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Slot {
    Capture,
    Golden,
    Sample,
    Difference,
}

/// One slot's encoded image, valid for the image with this hash.
struct Encoded {
    hash: u64,
    protocol: StatefulProtocol,
}

/// The station's image drawer: half blocks, or a `ratatui-image` protocol.
pub struct Graphics {
    /// `None`: our own half blocks (also when the terminal offers nothing
    /// better).
    picker: Option<Picker>,
    slots: HashMap<Slot, Encoded>,
}

impl Default for Graphics {
    fn default() -> Self {
        Self::halfblocks()
    }
}

impl Graphics {
    /// Half blocks only (tests, and terminals without a graphics protocol).
    pub fn halfblocks() -> Self {
        Self {
            picker: None,
            slots: HashMap::new(),
        }
    }

    /// Draw with this picker's protocol; a half-blocks picker draws with the
    /// station's own half blocks.
    pub fn with_picker(picker: Picker) -> Self {
        let picker = (picker.protocol_type() != ProtocolType::Halfblocks).then_some(picker);
        Self {
            picker,
            slots: HashMap::new(),
        }
    }

    /// Choose for the real terminal: query it in [`GraphicsMode::Auto`]
    /// (must run in raw mode, before any event is read), or force `mode`.
    /// A failed query gives half blocks; a forced protocol still asks the
    /// terminal for its font size (needed to size the pixels), falling back
    /// to 10×20 pixel cells.
    pub fn detect(mode: GraphicsMode) -> Self {
        if mode == GraphicsMode::Halfblocks {
            return Self::halfblocks();
        }
        // A terminal that does not answer every query (tmux) costs the
        // whole timeout once at start; 0.5 s is ample for a local or an
        // ssh terminal's reply.
        let options = ratatui_image::picker::cap_parser::QueryStdioOptions {
            timeout_ms: QUERY_TIMEOUT_MS,
            ..Default::default()
        };
        let queried = Picker::from_query_stdio_with_options(options).ok();
        let forced = match mode {
            GraphicsMode::Auto | GraphicsMode::Halfblocks => None,
            GraphicsMode::Sixel => Some(ProtocolType::Sixel),
            GraphicsMode::Kitty => Some(ProtocolType::Kitty),
            GraphicsMode::Iterm2 => Some(ProtocolType::Iterm2),
        };
        match (queried, forced) {
            (Some(p), None) => Self::with_picker(p),
            (None, None) => Self::halfblocks(),
            (q, Some(proto)) => {
                // `Picker::halfblocks` assumes 10×20 pixel cells.
                let mut p = q.unwrap_or_else(Picker::halfblocks);
                p.set_protocol_type(proto);
                Self::with_picker(p)
            }
        }
    }

    /// What the station draws images with, for the status line and the log.
    pub fn name(&self) -> &'static str {
        match self.picker.as_ref().map(|p| p.protocol_type()) {
            None | Some(ProtocolType::Halfblocks) => "half blocks",
            Some(ProtocolType::Sixel) => "sixel",
            Some(ProtocolType::Kitty) => "kitty",
            Some(ProtocolType::Iterm2) => "iTerm2",
        }
    }

    /// Font pixels per cell column when images are real pixels (the views
    /// are then rendered this much finer); 1 for half blocks.
    pub fn view_scale(&self) -> u32 {
        match &self.picker {
            Some(p) => u32::from(p.font_size().width).clamp(1, 16),
            None => 1,
        }
    }

    /// Draw `thumb` into `area` (aspect kept, top-left aligned, nearest
    /// pixel so a difference heatmap keeps its hard edges).
    pub fn draw(&mut self, f: &mut Frame, slot: Slot, thumb: &Thumb, area: Rect) {
        if area.width == 0 || area.height == 0 || thumb.width == 0 || thumb.height == 0 {
            return;
        }
        let Some(picker) = &self.picker else {
            f.render_widget(HalfBlocks(thumb), area);
            return;
        };
        let hash = thumb_hash(thumb);
        let fresh = match self.slots.get(&slot) {
            Some(e) => e.hash != hash,
            None => true,
        };
        if fresh {
            let Some(img) = to_image(thumb) else {
                f.render_widget(HalfBlocks(thumb), area);
                return;
            };
            self.slots.insert(
                slot,
                Encoded {
                    hash,
                    protocol: picker.new_resize_protocol(img),
                },
            );
        }
        if let Some(e) = self.slots.get_mut(&slot) {
            f.render_stateful_widget(
                StatefulImage::default().resize(Resize::Scale(Some(FilterType::Nearest))),
                area,
                &mut e.protocol,
            );
            // An encoding error leaves the area blank; show half blocks
            // instead of nothing, and drop the slot so the next frame
            // tries again.
            if let Some(Err(_)) = e.protocol.last_encoding_result() {
                self.slots.remove(&slot);
                f.render_widget(HalfBlocks(thumb), area);
            }
        }
    }

    /// Forget a slot's image (its screen is gone).
    pub fn forget(&mut self, slot: Slot) {
        self.slots.remove(&slot);
    }
}

fn thumb_hash(t: &Thumb) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    t.width.hash(&mut h);
    t.height.hash(&mut h);
    t.rgb.hash(&mut h);
    h.finish()
}

fn to_image(t: &Thumb) -> Option<DynamicImage> {
    let bytes: Vec<u8> = t.rgb.iter().flat_map(|p| p.iter().copied()).collect();
    RgbImage::from_raw(t.width, t.height, bytes).map(DynamicImage::ImageRgb8)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::Terminal;
    use ratatui::backend::TestBackend;

    fn thumb(w: u32, h: u32) -> Thumb {
        Thumb {
            width: w,
            height: h,
            rgb: (0..w * h)
                .map(|i| [(i * 7 % 256) as u8, (i * 13 % 256) as u8, 90])
                .collect(),
        }
    }

    fn symbols(t: &Terminal<TestBackend>) -> String {
        t.backend()
            .buffer()
            .content()
            .iter()
            .map(|c| c.symbol())
            .collect()
    }

    #[test]
    fn modes_parse_and_bad_names_are_named() {
        assert_eq!(GraphicsMode::parse("Sixel"), Ok(GraphicsMode::Sixel));
        assert_eq!(GraphicsMode::parse(""), Ok(GraphicsMode::Auto));
        assert_eq!(GraphicsMode::parse("blocks"), Ok(GraphicsMode::Halfblocks));
        let e = GraphicsMode::parse("vga").unwrap_err();
        assert!(e.contains("ABTF_TUI_GRAPHICS") && e.contains("vga"), "{e}");
    }

    #[test]
    fn halfblocks_draws_the_stations_own_blocks() {
        let mut g = Graphics::halfblocks();
        assert_eq!(g.name(), "half blocks");
        assert_eq!(g.view_scale(), 1);
        let mut t = Terminal::new(TestBackend::new(8, 4)).unwrap();
        let th = thumb(8, 8);
        t.draw(|f| g.draw(f, Slot::Capture, &th, f.area())).unwrap();
        assert!(symbols(&t).contains('▀'));
    }

    #[test]
    fn a_halfblocks_picker_means_our_own_blocks() {
        let g = Graphics::with_picker(Picker::halfblocks());
        assert_eq!(g.name(), "half blocks");
        assert!(g.picker.is_none());
    }

    #[test]
    fn sixel_writes_an_escape_sequence_and_encodes_once_per_image() {
        let mut p = Picker::halfblocks();
        p.set_protocol_type(ProtocolType::Sixel);
        let mut g = Graphics::with_picker(p);
        assert_eq!(g.name(), "sixel");
        assert_eq!(g.view_scale(), 10, "10×20 cells: 10 pixels per column");
        let mut t = Terminal::new(TestBackend::new(20, 6)).unwrap();
        let th = thumb(16, 16);
        t.draw(|f| g.draw(f, Slot::Golden, &th, f.area())).unwrap();
        let s = symbols(&t);
        assert!(s.contains("\x1bP"), "no sixel introducer in the buffer");
        assert!(!s.contains('▀'), "sixel mode fell back to half blocks");
        let first = g.slots[&Slot::Golden].hash;
        // Same image: kept; another image: re-encoded.
        t.draw(|f| g.draw(f, Slot::Golden, &th, f.area())).unwrap();
        assert_eq!(g.slots[&Slot::Golden].hash, first);
        let other = thumb(16, 15);
        t.draw(|f| g.draw(f, Slot::Golden, &other, f.area()))
            .unwrap();
        assert_ne!(g.slots[&Slot::Golden].hash, first);
        g.forget(Slot::Golden);
        assert!(g.slots.is_empty());
    }

    #[test]
    fn kitty_draws_too_and_empty_images_draw_nothing() {
        let mut p = Picker::halfblocks();
        p.set_protocol_type(ProtocolType::Kitty);
        let mut g = Graphics::with_picker(p);
        let mut t = Terminal::new(TestBackend::new(12, 5)).unwrap();
        let th = thumb(10, 10);
        t.draw(|f| g.draw(f, Slot::Sample, &th, f.area())).unwrap();
        assert!(symbols(&t).contains("\x1b_G"), "no kitty graphics command");
        let empty = Thumb {
            width: 0,
            height: 0,
            rgb: vec![],
        };
        t.draw(|f| g.draw(f, Slot::Difference, &empty, f.area()))
            .unwrap();
        assert!(!g.slots.contains_key(&Slot::Difference));
    }
}
