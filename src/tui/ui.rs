//! Drawing: a pure function of the [`App`] state onto a ratatui frame.
//!
//! Layout, top to bottom (fits 80×24, grows with the terminal): a title bar
//! with the run summary (always visible), three setting lines (profile,
//! golden model, part id), the screen's body, a status line and the help
//! bar. Images are drawn with half blocks (`▀`, foreground = upper pixel,
//! background = lower pixel), which every terminal with colour shows, or
//! through the terminal's graphics protocol ([`super::graphics`]).

use super::app::{
    App, Level, Outcome, Phase, ReportState, ResultState, ScanState, Screen, Stage, Thumb,
};
use super::graphics::{Graphics, Slot};
use ratatui::Frame;
use ratatui::buffer::Buffer;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Gauge, Paragraph, Widget, Wrap};

/// Width of the result screen's left column (defect list, light, report).
pub const LEFT_COLS: u16 = 36;
/// Rows outside the body: title, three settings, a rule, status, help.
pub const CHROME_ROWS: u16 = 7;
/// Rows of the PASS/FAIL banner (one where the terminal is short).
pub const BANNER_ROWS: u16 = 3;
/// Rows kept under the views for the defect list, at least.
pub const LIST_MIN_ROWS: u16 = 2;
/// Width of the defect list under the views when the response grid sits
/// beside it.
pub const LIST_COLS: u16 = 46;

/// Rows of the verdict banner in a result body `body_rows` tall: three, or
/// one on a short terminal (80×24), so the views keep their room.
pub fn banner_rows_for(body_rows: u16) -> u16 {
    if body_rows < 24 { 1 } else { BANNER_ROWS }
}

/// Side in view pixels (half blocks: a cell is 1 × 2) of each of the three
/// views in a result body of `cols` × `rows` cells: the three views side
/// by side across the whole width, as tall as the rows under the banner
/// allow with a label row above and [`LIST_MIN_ROWS`] below.
pub fn view_side(cols: u16, rows: u16) -> u16 {
    let w = cols.saturating_sub(4) / 3;
    let h_rows = rows
        .saturating_sub(banner_rows_for(rows) + 1 + LIST_MIN_ROWS)
        .max(2);
    w.min(2 * h_rows).max(4)
}

const PASS_BG: Color = Color::Rgb(0, 135, 0);
const FAIL_BG: Color = Color::Rgb(190, 0, 0);

/// Draw the whole station with half-block images (what the snapshot tests
/// pin).
pub fn draw(f: &mut Frame, app: &App) {
    draw_with(f, app, &mut Graphics::halfblocks());
}

/// Draw the whole station, images through `gfx` (half blocks, or the
/// terminal's graphics protocol).
pub fn draw_with(f: &mut Frame, app: &App, gfx: &mut Graphics) {
    let area = f.area();
    // A long message (a history error names its file) gets a second row.
    let status_rows = match &app.status {
        Some((_, m)) if m.chars().count() + 1 > area.width as usize => 2,
        _ => 1,
    };
    let [title, settings, rule, body, status, help] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(3),
        Constraint::Length(1),
        Constraint::Min(0),
        Constraint::Length(status_rows),
        Constraint::Length(help_rows(app, area.width)),
    ])
    .areas(area);
    draw_title(f, app, title);
    draw_settings(f, app, settings);
    f.render_widget(
        Paragraph::new("─".repeat(rule.width as usize)).style(Style::new().fg(Color::DarkGray)),
        rule,
    );
    match app.screen {
        Screen::Station => match &app.phase {
            Phase::Idle => draw_idle(f, app, body),
            Phase::Scanning(s) => draw_scanning(f, s, body, gfx),
            Phase::Result(r) => draw_result(f, r, body, gfx),
        },
        Screen::Golden => draw_golden(f, app, body),
        Screen::History => draw_history(f, app, body),
    }
    draw_status(f, app, status);
    draw_help(f, app, help);
    if let Some(sel) = app.profile_pick {
        draw_profile_pick(f, app, sel, body);
    }
    if let (Screen::Station, Phase::Result(r)) = (app.screen, &app.phase)
        && let Some(c) = &r.confirm
    {
        draw_confirm(f, &r.outcome, c, body);
    }
}

/// A box of `w` × `h` cells centred in `area` (clipped to it), cleared.
fn dialog_area(f: &mut Frame, area: Rect, w: u16, h: u16) -> Rect {
    let w = w.min(area.width);
    let h = h.min(area.height);
    let r = Rect::new(
        area.x + (area.width - w) / 2,
        area.y + (area.height - h) / 2,
        w,
        h,
    );
    f.render_widget(ratatui::widgets::Clear, r);
    r
}

/// F2's list of profiles: ↑↓ choose, Enter takes, Esc keeps the current one.
fn draw_profile_pick(f: &mut Frame, app: &App, sel: usize, area: Rect) {
    let n = app.profiles.len().max(1) as u16;
    let r = dialog_area(f, area, 44, n + 3);
    let mut lines = Vec::new();
    for (i, p) in app.profiles.iter().enumerate() {
        let mark = if i == app.profile { "●" } else { " " };
        let text = format!(" {mark} {}", clip(&p.name, 38));
        let style = if i == sel {
            Style::new().add_modifier(Modifier::REVERSED)
        } else {
            Style::new()
        };
        lines.push(Line::from(Span::styled(text, style)));
    }
    lines.push(Line::from(Span::styled(
        " ↑↓ choose · Enter take · Esc keep",
        Style::new().fg(Color::DarkGray),
    )));
    f.render_widget(
        Paragraph::new(lines).block(
            ratatui::widgets::Block::bordered()
                .title(" Profile (● = current) ")
                .border_style(Style::new().fg(Color::Cyan)),
        ),
        r,
    );
}

/// F7's confirmation: a part that did not pass against the current golden
/// model joins it only with a typed reason (it is logged in audit.csv).
fn draw_confirm(f: &mut Frame, o: &Outcome, c: &super::app::ConfirmAdd, area: Rect) {
    let r = dialog_area(f, area, 64, 9);
    let warn = Style::new().fg(Color::Yellow).add_modifier(Modifier::BOLD);
    let lines = vec![
        Line::from(Span::styled(
            format!(
                " Add {} ({}) to the golden model?",
                clip(&o.part_id, 24),
                c.verdict
            ),
            warn,
        )),
        Line::raw(" It would become the standard: its defects pass from then on."),
        Line::raw(" Type why (logged in the model's audit.csv):"),
        Line::from(vec![
            Span::raw(" > "),
            Span::styled(c.reason.clone(), Style::new().add_modifier(Modifier::BOLD)),
            Span::styled("█", Style::new().add_modifier(Modifier::SLOW_BLINK)),
        ]),
        Line::raw(""),
        Line::from(vec![
            Span::styled(" Enter ", key_style()),
            Span::raw(" add   "),
            Span::styled(" Esc ", key_style()),
            Span::raw(" cancel (the model stays as it is)"),
        ]),
    ];
    f.render_widget(
        Paragraph::new(lines).wrap(Wrap { trim: false }).block(
            ratatui::widgets::Block::bordered()
                .title(" Confirm: add a part that did not pass ")
                .border_style(Style::new().fg(Color::Yellow)),
        ),
        r,
    );
}

fn draw_title(f: &mut Frame, app: &App, area: Rect) {
    let screen = match app.screen {
        Screen::Station => "station",
        Screen::Golden => "golden model",
        Screen::History => "history",
    };
    let run = format!(
        "run: {} parts · {} pass · {} fail ",
        app.run.count, app.run.passed, app.run.failed
    );
    let left = format!(" abtf-inspect · {screen}");
    let pad = (area.width as usize).saturating_sub(left.chars().count() + run.chars().count());
    let line = Line::from(vec![
        Span::styled(left, Style::new().add_modifier(Modifier::BOLD)),
        Span::raw(" ".repeat(pad)),
        Span::raw(run),
    ]);
    f.render_widget(
        Paragraph::new(line).style(Style::new().bg(Color::Blue).fg(Color::White)),
        area,
    );
}

fn key_style() -> Style {
    Style::new().fg(Color::Black).bg(Color::Gray)
}

fn draw_settings(f: &mut Frame, app: &App, area: Rect) {
    let label = |s: &'static str| Span::styled(s, Style::new().fg(Color::DarkGray));
    let defect = match app.rig {
        super::app::Rig::Virtual => app.defect.map(|d| d.name()).unwrap_or("none"),
        super::app::Rig::Folder | super::app::Rig::Command => "-",
    };
    let golden = match (&app.golden.summary, &app.golden.missing) {
        (Some(g), _) => Span::raw(format!(
            "{} parts, version {}, updated {}",
            g.parts,
            crate::golden::audit::short_version(&g.version),
            short_time(&g.updated_utc)
        )),
        (None, Some(_)) => Span::styled(
            "none yet: F4, then B to build",
            Style::new().fg(Color::Yellow),
        ),
        (None, None) => Span::raw("…"),
    };
    let cursor = if app.screen == Screen::Station && !app.busy() {
        Span::styled("█", Style::new().add_modifier(Modifier::SLOW_BLINK))
    } else {
        Span::raw("")
    };
    let lines = vec![
        Line::from(vec![
            label(" Profile "),
            Span::styled(
                app.profile_name(),
                Style::new().add_modifier(Modifier::BOLD),
            ),
            label("   Rig "),
            Span::raw(app.rig.name()),
            label("   Defect on virtual part "),
            Span::raw(defect),
        ]),
        Line::from(vec![label(" Golden  "), golden]),
        Line::from({
            let mut spans = vec![
                label(" Part id "),
                Span::styled(
                    app.part_input.clone(),
                    Style::new().add_modifier(Modifier::BOLD),
                ),
                cursor,
            ];
            if !app.queue.is_empty() {
                let ids: Vec<String> = app
                    .queue
                    .iter()
                    .map(|q| crate::textsafe::escape_control(q))
                    .collect();
                spans.push(Span::styled(
                    format!("   queued ({}) ", ids.len()),
                    Style::new().fg(Color::DarkGray),
                ));
                spans.push(Span::raw(ids.join(", ")));
            }
            spans
        }),
    ];
    f.render_widget(Paragraph::new(lines), area);
}

/// "2026-12-13T14:00:00Z" → "2026-12-13 14:00 UTC".
fn short_time(t: &str) -> String {
    match (t.get(..10), t.get(11..16)) {
        (Some(d), Some(hm)) => format!("{d} {hm} UTC"),
        _ => t.to_string(),
    }
}

fn draw_idle(f: &mut Frame, app: &App, area: Rect) {
    let mut lines = vec![
        Line::raw(""),
        Line::from(Span::styled(
            " Type the part id (or scan its barcode) and press Enter.",
            Style::new().add_modifier(Modifier::BOLD),
        )),
        match app.rig {
            super::app::Rig::Virtual => {
                Line::raw(" The virtual rig scans the part under every lighting situation,")
            }
            super::app::Rig::Folder => Line::raw(format!(
                " Its capture folder {}/<part id>/ is built,",
                app.paths.inbox.display()
            )),
            super::app::Rig::Command => {
                Line::raw(" The hardware rig captures it under every lighting situation,")
            }
        },
        Line::raw(" then it is compared with the golden model: PASS or FAIL."),
        Line::raw(""),
        Line::raw(" F3 chooses a defect the virtual rig puts on the next part;"),
        Line::raw(" F8 switches the rig: virtual, capture folders, hardware."),
    ];
    if app.golden.summary.is_none() {
        lines.push(Line::raw(""));
        lines.push(Line::from(Span::styled(
            format!(
                " No golden model for profile {} yet: press F4, then B.",
                app.profile_name()
            ),
            Style::new().fg(Color::Yellow),
        )));
    }
    f.render_widget(Paragraph::new(lines).wrap(Wrap { trim: false }), area);
}

fn draw_scanning(f: &mut Frame, s: &ScanState, area: Rect, gfx: &mut Graphics) {
    let thumb_cols = (area.width / 3).min(2 * area.height.saturating_sub(1));
    let [left, right] =
        Layout::horizontal([Constraint::Min(20), Constraint::Length(thumb_cols)]).areas(area);
    let stage = match s.stage {
        Stage::Scanning => "scanning",
        Stage::Comparing => "comparing with the golden model",
        Stage::Cancelling => "cancelling…",
    };
    let ratio = if s.total > 0 {
        (s.done as f64 / s.total as f64).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let rate = match (s.rate(), s.eta_s()) {
        (Some(r), Some(eta)) if s.done < s.total => format!(" · {r:.0} /s · ETA {eta:.1} s"),
        (Some(r), _) => format!(" · {r:.0} /s"),
        _ => String::new(),
    };
    let rows = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(1),
        Constraint::Length(1),
        Constraint::Length(1),
        Constraint::Length(1),
        Constraint::Min(0),
    ])
    .split(left);
    f.render_widget(
        Paragraph::new(Line::from(vec![
            Span::raw(" Part "),
            Span::styled(s.part_id.clone(), Style::new().add_modifier(Modifier::BOLD)),
            Span::raw(format!(": {stage}")),
        ])),
        rows[1],
    );
    f.render_widget(
        Gauge::default()
            .gauge_style(Style::new().fg(Color::Cyan).bg(Color::Black))
            .ratio(ratio)
            .label(format!("{}/{}", s.done, s.total)),
        rows[2].inner(ratatui::layout::Margin::new(1, 0)),
    );
    f.render_widget(
        Paragraph::new(format!(
            " lighting situations {} of {}{rate}",
            s.done, s.total
        )),
        rows[3],
    );
    f.render_widget(
        Paragraph::new(" Esc cancels; nothing half-written is left behind.")
            .style(Style::new().fg(Color::DarkGray)),
        rows[4],
    );
    if right.width > 2 && right.height > 1 {
        let [label, img] =
            Layout::vertical([Constraint::Length(1), Constraint::Min(1)]).areas(right);
        f.render_widget(Paragraph::new("latest capture"), label);
        if let Some(t) = &s.thumb {
            gfx.draw(f, Slot::Capture, t, img);
        }
    }
}

fn verdict_banner(o: &Outcome, report: Option<&ReportState>) -> Paragraph<'static> {
    let (word, bg) = if o.pass {
        ("✔  P A S S", PASS_BG)
    } else {
        ("✘  F A I L", FAIL_BG)
    };
    let defects = match o.defects.len() {
        0 => "no defects".to_string(),
        1 => "1 defect".to_string(),
        n => format!("{n} defects"),
    };
    let report = match report {
        None => "F6 exports the report".to_string(),
        Some(ReportState::Writing) => "writing the report…".to_string(),
        Some(ReportState::Done(p)) => format!("report: {}", p.display()),
        Some(ReportState::Failed(_)) => "report failed (see below); F6 retries".to_string(),
    };
    Paragraph::new(vec![
        Line::from(Span::styled(
            word,
            Style::new().add_modifier(Modifier::BOLD),
        )),
        Line::raw(format!(
            "part {} · {defects} · {:.1} s",
            o.part_id, o.seconds
        )),
        Line::raw(report),
    ])
    .alignment(ratatui::layout::Alignment::Center)
    .style(Style::new().bg(bg).fg(Color::White))
}

fn draw_result(f: &mut Frame, r: &ResultState, area: Rect, gfx: &mut Graphics) {
    let bh = banner_rows_for(area.height);
    let [banner, rest] = Layout::vertical([Constraint::Length(bh), Constraint::Min(0)]).areas(area);
    if bh >= BANNER_ROWS {
        f.render_widget(verdict_banner(&r.outcome, r.report.as_ref()), banner);
    } else {
        f.render_widget(verdict_line(&r.outcome, r.report.as_ref()), banner);
    }
    // The views across the whole width, the list (and the response grid
    // where there is room) below.
    let side = view_side(area.width, area.height);
    let view_rows = side.div_ceil(2).min(rest.height.saturating_sub(1));
    let [views, bottom] =
        Layout::vertical([Constraint::Length(view_rows + 1), Constraint::Min(0)]).areas(rest);
    draw_views(f, r, views, side, gfx);
    if bottom.width >= LIST_COLS + 24 && bottom.height >= 4 {
        let [list, _, grid] = Layout::horizontal([
            Constraint::Length(LIST_COLS),
            Constraint::Length(2),
            Constraint::Min(0),
        ])
        .areas(bottom);
        draw_defects(f, r, list);
        draw_response(f, r, grid);
    } else {
        draw_defects(f, r, bottom);
    }
}

/// The verdict in one line (short terminals).
fn verdict_line(o: &Outcome, report: Option<&ReportState>) -> Paragraph<'static> {
    let (word, bg) = if o.pass {
        ("✔ PASS", PASS_BG)
    } else {
        ("✘ FAIL", FAIL_BG)
    };
    let report = match report {
        None => "F6 report".to_string(),
        Some(ReportState::Writing) => "writing the report…".to_string(),
        Some(ReportState::Done(_)) => "report written (F6)".to_string(),
        Some(ReportState::Failed(_)) => "report failed; F6 retries".to_string(),
    };
    Paragraph::new(Line::from(vec![
        Span::styled(
            format!(" {word} "),
            Style::new().add_modifier(Modifier::BOLD),
        ),
        Span::raw(format!(
            " part {} · {} defect{} · {:.1} s · {report}",
            o.part_id,
            o.defects.len(),
            if o.defects.len() == 1 { "" } else { "s" },
            o.seconds
        )),
    ]))
    .style(Style::new().bg(bg).fg(Color::White))
}

fn draw_defects(f: &mut Frame, r: &ResultState, area: Rect) {
    let o = &r.outcome;
    if area.height <= 3 {
        draw_defects_compact(f, r, area);
        return;
    }
    let mut lines = vec![Line::from(Span::styled(
        format!(" Defects ({})", o.defects.len()),
        Style::new().add_modifier(Modifier::BOLD | Modifier::UNDERLINED),
    ))];
    if o.defects.is_empty() {
        lines.push(Line::raw(" none found"));
    } else {
        lines.push(Line::from(Span::styled(
            "  #  class    area mm²  peak z light",
            Style::new().fg(Color::DarkGray),
        )));
    }
    // Keep the selected defect in view.
    let room = area.height.saturating_sub(7).max(1) as usize;
    let first = r.selected.saturating_sub(room.saturating_sub(1));
    for (i, d) in o.defects.iter().enumerate().skip(first).take(room) {
        let sel = i == r.selected;
        let text = format!(
            "{}{:>2} {:<8}{:>8.2} {:>6.1} θ{:.0}φ{:.0}",
            if sel { "▶" } else { " " },
            d.id,
            d.class,
            d.area_mm2,
            d.peak_score,
            d.theta_deg,
            d.phi_deg
        );
        let style = if sel {
            Style::new().add_modifier(Modifier::REVERSED)
        } else {
            Style::new()
        };
        lines.push(Line::from(Span::styled(text, style)));
    }
    if let Some(d) = o.defects.get(r.selected) {
        let (cx, cy) = d.centroid;
        let at = if o.mm_per_px > 0.0 {
            format!(
                " #{} at x {:.1} y {:.1} mm, {:.1}×{:.1} mm",
                d.id,
                cx * o.mm_per_px,
                cy * o.mm_per_px,
                d.bbox.2 as f64 * o.mm_per_px,
                d.bbox.3 as f64 * o.mm_per_px
            )
        } else {
            format!(" #{} at x {cx:.0} y {cy:.0} px", d.id)
        };
        lines.push(Line::from(Span::styled(at, Style::new().fg(Color::Cyan))));
        if o.threshold > 0.0 {
            lines.push(Line::from(Span::styled(
                format!(
                    " peak z {:.1} = {:.1}× the limit {:.1}",
                    d.peak_score,
                    d.peak_score as f64 / o.threshold,
                    o.threshold
                ),
                Style::new().fg(Color::Cyan),
            )));
        }
    }
    let (t, p) = r.light;
    if let (Some(th), Some(ph)) = (o.thetas.get(t), o.phis.get(p)) {
        let zoom = if !r.whole_part && !o.defects.is_empty() {
            " · zoom"
        } else {
            ""
        };
        lines.push(Line::raw(format!(" light θ {th:.1}° φ {ph:.1}°{zoom}")));
    }
    if let Some(ReportState::Failed(e)) = &r.report {
        lines.push(Line::from(Span::styled(
            format!(" report: {e}"),
            Style::new().fg(Color::Red),
        )));
    }
    f.render_widget(Paragraph::new(lines).wrap(Wrap { trim: false }), area);
}

/// The selected defect in two lines (short terminals): ↑↓ steps through
/// the list.
fn draw_defects_compact(f: &mut Frame, r: &ResultState, area: Rect) {
    let o = &r.outcome;
    let mut lines = Vec::new();
    match o.defects.get(r.selected) {
        None => lines.push(Line::raw(" Defects: none found")),
        Some(d) => {
            let times = if o.threshold > 0.0 {
                format!(" ({:.1}× limit)", d.peak_score as f64 / o.threshold)
            } else {
                String::new()
            };
            lines.push(Line::from(vec![
                Span::styled(
                    format!(" Defect {} of {} (↑↓) ", r.selected + 1, o.defects.len()),
                    Style::new().add_modifier(Modifier::BOLD),
                ),
                Span::raw(format!(
                    "#{} {} {:.2} mm², z {:.1}{times}, shows at θ{:.0} φ{:.0}",
                    d.id, d.class, d.area_mm2, d.peak_score, d.theta_deg, d.phi_deg
                )),
            ]));
            let (cx, cy) = d.centroid;
            let at = if o.mm_per_px > 0.0 {
                format!(
                    " at x {:.1} y {:.1} mm, {:.1}×{:.1} mm",
                    cx * o.mm_per_px,
                    cy * o.mm_per_px,
                    d.bbox.2 as f64 * o.mm_per_px,
                    d.bbox.3 as f64 * o.mm_per_px
                )
            } else {
                format!(" at x {cx:.0} y {cy:.0} px")
            };
            let (t, p) = r.light;
            let light = match (o.thetas.get(t), o.phis.get(p)) {
                (Some(th), Some(ph)) => format!(" · light θ {th:.1}° φ {ph:.1}°"),
                _ => String::new(),
            };
            let zoom = if !r.whole_part {
                " · zoom (Tab: whole part)"
            } else {
                ""
            };
            lines.push(Line::from(Span::styled(
                format!("{at}{light}{zoom}"),
                Style::new().fg(Color::Cyan),
            )));
        }
    }
    match &r.report {
        Some(ReportState::Failed(e)) => lines.push(Line::from(Span::styled(
            format!(" report: {e}"),
            Style::new().fg(Color::Red),
        ))),
        Some(ReportState::Done(p)) if o.defects.is_empty() => lines.push(Line::from(Span::styled(
            format!(" report: {}", p.display()),
            Style::new().fg(Color::DarkGray),
        ))),
        _ => {}
    }
    f.render_widget(Paragraph::new(lines), area);
}

fn draw_views(f: &mut Frame, r: &ResultState, area: Rect, side: u16, gfx: &mut Graphics) {
    if area.width < 6 || area.height < 3 {
        return;
    }
    let view_rows = side.div_ceil(2).min(area.height.saturating_sub(1));
    let [labels, images] =
        Layout::vertical([Constraint::Length(1), Constraint::Length(view_rows)]).areas(area);
    let cols = Layout::horizontal([
        Constraint::Length(side as u16),
        Constraint::Length(1),
        Constraint::Length(side as u16),
        Constraint::Length(1),
        Constraint::Length(side as u16),
        Constraint::Min(0),
    ])
    .split(images);
    let lcols = Layout::horizontal([
        Constraint::Length(side as u16),
        Constraint::Length(1),
        Constraint::Length(side as u16),
        Constraint::Length(1),
        Constraint::Length(side as u16),
        Constraint::Min(0),
    ])
    .split(labels);
    let names = [
        "golden".to_string(),
        "sample".to_string(),
        match r.outcome.threshold {
            t if t > 0.0 => format!("difference ±{t:.0} z"),
            _ => "difference".to_string(),
        },
    ];
    for (i, name) in names.iter().enumerate() {
        f.render_widget(
            Paragraph::new(name.clone()).style(Style::new().fg(Color::DarkGray)),
            lcols[2 * i],
        );
    }
    match (&r.views, &r.view_error) {
        (_, Some(e)) => f.render_widget(
            Paragraph::new(format!("views: {e}"))
                .style(Style::new().fg(Color::Red))
                .wrap(Wrap { trim: true }),
            images,
        ),
        (Some(v), None) => {
            gfx.draw(f, Slot::Golden, &v.golden, cols[0]);
            gfx.draw(f, Slot::Sample, &v.sample, cols[2]);
            gfx.draw(f, Slot::Difference, &v.difference, cols[4]);
        }
        (None, None) => f.render_widget(Paragraph::new("rendering…"), images),
    }
}

/// The selected defect's angular response (θ down, φ across) with its axes.
fn draw_response(f: &mut Frame, r: &ResultState, area: Rect) {
    if area.height < 2 {
        return;
    }
    let o = &r.outcome;
    let [label, axis, grid] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(1),
        Constraint::Min(1),
    ])
    .areas(area);
    let dim = Style::new().fg(Color::DarkGray);
    match o.defects.get(r.selected) {
        Some(d) => {
            let max = d
                .response
                .iter()
                .flatten()
                .copied()
                .filter(|v| v.is_finite())
                .fold(0f32, f32::max);
            f.render_widget(
                Paragraph::new(format!(
                    "#{} mean |z| per light: black 0 → white {max:.1} (× = light)",
                    d.id
                ))
                .style(dim),
                label,
            );
            let (t0, t1) = (
                o.thetas.first().copied().unwrap_or(0.0),
                o.thetas.last().copied().unwrap_or(0.0),
            );
            let (p0, p1) = (
                o.phis.first().copied().unwrap_or(0.0),
                o.phis.last().copied().unwrap_or(0.0),
            );
            f.render_widget(
                Paragraph::new(format!(
                    "θ {t0:.0}° (top) → {t1:.0}° (bottom) × φ {p0:.0}° (left) → {p1:.0}° (right)"
                ))
                .style(dim),
                axis,
            );
            f.render_widget(
                HeatGrid {
                    values: &d.response,
                    cursor: r.light,
                },
                grid,
            );
        }
        None => f.render_widget(
            Paragraph::new("←→ φ, PgUp/PgDn θ change the light").style(dim),
            label,
        ),
    }
}

fn draw_golden(f: &mut Frame, app: &App, area: Rect) {
    let mut lines = vec![
        Line::raw(""),
        Line::from(vec![
            Span::raw(" Folder   "),
            Span::raw(app.golden_dir().display().to_string()),
        ]),
    ];
    match (&app.golden.summary, &app.golden.missing) {
        (Some(g), _) => {
            lines.push(Line::from(vec![
                Span::raw(" Parts    "),
                Span::styled(
                    g.parts.to_string(),
                    Style::new().add_modifier(Modifier::BOLD),
                ),
                Span::raw(format!(
                    "   updated {}   created {}",
                    short_time(&g.updated_utc),
                    short_time(&g.created_utc)
                )),
            ]));
            lines.push(Line::raw(format!(
                " Version  {} (changes with every part added or removed)",
                crate::golden::audit::short_version(&g.version)
            )));
            // A part that joined without passing is marked: it is the
            // standard now, and the log says who added it and why.
            let mut holds = vec![Span::raw(" Holds    ")];
            for (i, id) in g.part_ids.iter().enumerate() {
                if i > 0 {
                    holds.push(Span::raw(", "));
                }
                let v = g.part_verdicts.get(i).map(String::as_str).unwrap_or("");
                match v {
                    "" | "-" | "pass" => holds.push(Span::raw(id.clone())),
                    other => holds.push(Span::styled(
                        format!("{id} [{}]", other.to_uppercase()),
                        Style::new().fg(Color::Yellow).add_modifier(Modifier::BOLD),
                    )),
                }
            }
            lines.push(Line::from(holds));
            if !g.audit_tail.is_empty() {
                lines.push(Line::raw(""));
                lines.push(Line::from(Span::styled(
                    format!(
                        " Audit log (last {}; all in {})",
                        g.audit_tail.len(),
                        crate::golden::AUDIT_FILE
                    ),
                    Style::new().add_modifier(Modifier::UNDERLINED),
                )));
                for [time, action, part, verdict, reason] in &g.audit_tail {
                    let t = short_time(time).trim_end_matches(" UTC").to_string();
                    let reason = if reason.is_empty() {
                        String::new()
                    } else {
                        format!(" \"{}\"", crate::textsafe::escape_control(reason))
                    };
                    let style = if matches!(verdict.as_str(), "fail" | "invalid" | "unknown") {
                        Style::new().fg(Color::Yellow)
                    } else {
                        Style::new().fg(Color::DarkGray)
                    };
                    lines.push(Line::from(Span::styled(
                        format!(
                            " {t} {action:<7} {} {verdict}{reason}",
                            clip(&crate::textsafe::escape_control(part), 16)
                        ),
                        style,
                    )));
                }
            }
        }
        (None, Some(m)) => lines.push(Line::from(Span::styled(
            format!(" {m}"),
            Style::new().fg(Color::Yellow),
        ))),
        (None, None) => lines.push(Line::raw(" reading…")),
    }
    lines.push(Line::raw(""));
    lines.push(Line::from(vec![
        Span::styled(" B ", key_style()),
        Span::raw(match app.rig {
            super::app::Rig::Virtual => format!(
                " build a new model from {} good parts scanned now",
                super::app::GOLDEN_BUILD_PARTS
            ),
            super::app::Rig::Folder | super::app::Rig::Command => format!(
                " build a new model from the good parts' capture folders in {}",
                app.paths.golden_inbox.display()
            ),
        }),
    ]));
    if app.rig == super::app::Rig::Command {
        lines.push(Line::from(vec![
            Span::styled(" C ", key_style()),
            Span::raw(
                " capture the good part now on the rig into that inbox; swap parts between Cs",
            ),
        ]));
    }
    lines.push(Line::from(vec![
        Span::styled(" E ", key_style()),
        Span::raw(format!(
            " extend it with the {} parts that passed in this run",
            app.passed_scans.len()
        )),
    ]));
    lines.push(Line::raw("     (F7 on a result adds that one part)"));
    let n = lines.len() as u16;
    f.render_widget(Paragraph::new(lines).wrap(Wrap { trim: false }), area);
    if let Some(j) = &app.golden.job {
        let y = area.y + n + 1;
        if y + 2 <= area.y + area.height {
            let label_area = Rect::new(area.x, y, area.width, 1);
            let gauge_area = Rect::new(area.x + 1, y + 1, area.width.saturating_sub(2), 1);
            f.render_widget(
                Paragraph::new(format!(" {} (Esc cancels)", j.label)),
                label_area,
            );
            let ratio = if j.total > 0 {
                (j.done as f64 / j.total as f64).clamp(0.0, 1.0)
            } else {
                0.0
            };
            f.render_widget(
                Gauge::default()
                    .gauge_style(Style::new().fg(Color::Yellow).bg(Color::Black))
                    .ratio(ratio)
                    .label(format!("{}/{}", j.done, j.total)),
                gauge_area,
            );
        }
    }
}

fn draw_history(f: &mut Frame, app: &App, area: Rect) {
    let h = &app.history;
    let visible = h.visible();
    let mut lines = vec![Line::from(vec![
        Span::raw(" Filter "),
        Span::styled(h.filter.clone(), Style::new().add_modifier(Modifier::BOLD)),
        Span::styled("█", Style::new().add_modifier(Modifier::SLOW_BLINK)),
        Span::styled(
            format!("   {} of {} inspections", visible.len(), h.rows.len()),
            Style::new().fg(Color::DarkGray),
        ),
    ])];
    if let Some(e) = &h.error {
        lines.push(Line::from(Span::styled(
            format!(" {e}"),
            Style::new().fg(Color::Red),
        )));
    } else if h.loading {
        lines.push(Line::raw(" loading…"));
    }
    lines.push(Line::from(Span::styled(
        format!(
            " {:<17} {:<16} {:<8} {:<4} {:>3} {:<9} report",
            "time (UTC)", "part", "profile", "res.", "def", "golden"
        ),
        Style::new().add_modifier(Modifier::UNDERLINED),
    )));
    let room = area.height.saturating_sub(lines.len() as u16 + 2).max(1) as usize;
    let first = h.selected.saturating_sub(room.saturating_sub(1));
    for (i, r) in visible.iter().enumerate().skip(first).take(room) {
        let verdict_style = if r.verdict == "pass" {
            Style::new().fg(Color::Green)
        } else {
            Style::new().fg(Color::Red).add_modifier(Modifier::BOLD)
        };
        let mut base = Style::new();
        if i == h.selected {
            base = base.add_modifier(Modifier::REVERSED);
        }
        let time = short_time(&r.time_utc).trim_end_matches(" UTC").to_string();
        lines.push(Line::from(vec![
            Span::styled(
                format!(
                    " {:<17} {:<16} {:<8} ",
                    time,
                    clip(&r.part_id, 16),
                    clip(&r.profile, 8)
                ),
                base,
            ),
            Span::styled(
                format!("{:<4}", r.verdict.to_uppercase()),
                verdict_style.patch(base),
            ),
            Span::styled(
                format!(
                    " {:>3} {:<9} {}",
                    r.defect_count,
                    history_version(app, r),
                    if r.report_path.is_empty() { "-" } else { "yes" }
                ),
                base,
            ),
        ]));
    }
    if visible
        .iter()
        .any(|r| history_version(app, r).ends_with('*'))
    {
        lines.push(Line::from(Span::styled(
            " * judged against an earlier version of its golden model (it changed since)",
            Style::new().fg(Color::Yellow),
        )));
    }
    if let Some(r) = visible.get(h.selected) {
        lines.push(Line::raw(""));
        let report = if r.report_path.is_empty() {
            "not exported".to_string()
        } else {
            r.report_path.clone()
        };
        lines.push(Line::from(Span::styled(
            format!(" report: {report}"),
            Style::new().fg(Color::DarkGray),
        )));
    }
    f.render_widget(Paragraph::new(lines).wrap(Wrap { trim: false }), area);
}

/// A history row's golden version as shown: 8 hex digits, `*` when its
/// model has another version now, `-` when the row records none.
fn history_version(app: &App, r: &crate::history::HistoryRecord) -> String {
    if r.golden_version.is_empty() {
        return "-".into();
    }
    let short = crate::golden::audit::short_version(&r.golden_version).to_string();
    match app.history.current_versions.get(&r.golden) {
        Some(now) if *now != r.golden_version => format!("{short}*"),
        _ => short,
    }
}

fn clip(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        let mut t: String = s.chars().take(n.saturating_sub(1)).collect();
        t.push('…');
        t
    }
}

fn draw_status(f: &mut Frame, app: &App, area: Rect) {
    let Some((level, msg)) = &app.status else {
        return;
    };
    let style = match level {
        Level::Info => Style::new().fg(Color::Cyan),
        Level::Warn => Style::new().fg(Color::Yellow),
        Level::Error => Style::new().fg(Color::Red).add_modifier(Modifier::BOLD),
    };
    f.render_widget(
        Paragraph::new(format!(" {msg}"))
            .style(style)
            .wrap(Wrap { trim: false }),
        area,
    );
}

/// The keys that work now, most important first (cut at the width).
pub fn help_keys(app: &App) -> Vec<(&'static str, &'static str)> {
    match app.screen {
        Screen::Station => match &app.phase {
            Phase::Scanning(_) => vec![("Esc", "cancel scan"), ("^C", "quit")],
            Phase::Result(r) if r.confirm.is_some() => vec![
                ("type", "reason"),
                ("Enter", "add to golden"),
                ("Esc", "cancel"),
            ],
            Phase::Result(_) => vec![
                ("id⏎", "next"),
                ("↑↓", "defect"),
                ("←→", "light"),
                ("Tab", "zoom"),
                ("F6", "report"),
                ("F7", "+golden"),
                ("F4", "golden"),
                ("F5", "history"),
                ("F2", "profile"),
                ("F3", "defect"),
                ("F8", "rig"),
                ("^C", "quit"),
            ],
            Phase::Idle => vec![
                ("Enter", "scan"),
                ("F2", "profile"),
                ("F3", "defect"),
                ("F4", "golden"),
                ("F5", "history"),
                ("F8", "rig"),
                ("^C", "quit"),
            ],
        },
        Screen::Golden => {
            let mut keys = vec![("B", "build")];
            if app.rig == super::app::Rig::Command {
                keys.push(("C", "capture good part"));
            }
            keys.extend([
                ("E", "extend"),
                ("Esc", "back/cancel"),
                ("F5", "history"),
                ("^C", "quit"),
            ]);
            keys
        }
        Screen::History => vec![
            ("type", "filter"),
            ("↑↓", "select"),
            ("Enter", "open"),
            ("Esc", "clear/back"),
            ("F4", "golden"),
            ("^C", "quit"),
        ],
    }
}

/// Rows the help bar needs at `width` columns: one, or two where the keys
/// of the screen do not fit in one (no key is ever dropped silently).
pub fn help_rows(app: &App, width: u16) -> u16 {
    let total: usize = help_keys(app)
        .iter()
        .map(|(k, l)| k.chars().count() + l.chars().count() + 2)
        .sum();
    if total > width as usize { 2 } else { 1 }
}

fn draw_help(f: &mut Frame, app: &App, area: Rect) {
    let mut lines = vec![Vec::new()];
    let mut used = 0usize;
    for (k, label) in help_keys(app) {
        let w = k.chars().count() + label.chars().count() + 2;
        if used + w > area.width as usize {
            if lines.len() as u16 >= area.height {
                break;
            }
            lines.push(Vec::new());
            used = 0;
        }
        let row = lines.last_mut().expect("one row at least");
        row.push(Span::styled(k, key_style()));
        row.push(Span::raw(format!(" {label} ")));
        used += w;
    }
    f.render_widget(
        Paragraph::new(lines.into_iter().map(Line::from).collect::<Vec<_>>()),
        area,
    );
}

/// An image drawn with half blocks, fitted into the area (aspect kept,
/// nearest pixel), top-left aligned.
pub struct HalfBlocks<'a>(pub &'a Thumb);

impl Widget for HalfBlocks<'_> {
    fn render(self, area: Rect, buf: &mut Buffer) {
        let t = self.0;
        if area.width == 0 || area.height == 0 || t.width == 0 || t.height == 0 {
            return;
        }
        // Target pixels: width cols × 2·height rows; square pixels.
        let (aw, ah) = (area.width as f64, 2.0 * area.height as f64);
        let scale = (aw / t.width as f64).min(ah / t.height as f64);
        let w = ((t.width as f64 * scale).floor() as u16).clamp(1, area.width);
        let h_px = ((t.height as f64 * scale).floor() as u32).max(1);
        let rows = (h_px as u16).div_ceil(2).min(area.height);
        let px = |x: u16, y: u32| {
            let sx = (x as f64 / scale) as u32;
            let sy = (y as f64 / scale) as u32;
            let [r, g, b] = t.at(sx.min(t.width - 1), sy.min(t.height - 1));
            Color::Rgb(r, g, b)
        };
        for row in 0..rows {
            for col in 0..w {
                let top = px(col, 2 * row as u32);
                let bottom = if 2 * row as u32 + 1 < h_px {
                    px(col, 2 * row as u32 + 1)
                } else {
                    Color::Reset
                };
                if let Some(c) = buf.cell_mut((area.x + col, area.y + row)) {
                    c.set_symbol("▀").set_fg(top).set_bg(bottom);
                }
            }
        }
    }
}

/// Colour of a response value `t` in [0, 1]: black → red → yellow → white.
pub fn heat_color(t: f32) -> Color {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let ch = |a: f32| (a.clamp(0.0, 1.0) * 255.0).round() as u8;
    Color::Rgb(ch(3.0 * t), ch(3.0 * t - 1.0), ch(3.0 * t - 2.0))
}

/// A θ × φ grid of a defect's response: θ down (two per row, half
/// blocks), φ across; the cell of the current light is marked `×`.
pub struct HeatGrid<'a> {
    /// `values[θ][φ]`.
    pub values: &'a [Vec<f32>],
    /// (θ index, φ index) of the light.
    pub cursor: (usize, usize),
}

impl Widget for HeatGrid<'_> {
    fn render(self, area: Rect, buf: &mut Buffer) {
        let nt = self.values.len();
        let np = self.values.iter().map(Vec::len).max().unwrap_or(0);
        if nt == 0 || np == 0 || area.width == 0 || area.height == 0 {
            return;
        }
        let max = self
            .values
            .iter()
            .flatten()
            .copied()
            .filter(|v| v.is_finite())
            .fold(0f32, f32::max);
        let cell_w = (area.width as usize / np).clamp(1, 3) as u16;
        let cols = (area.width / cell_w).min(np as u16);
        let rows = (nt as u16).div_ceil(2).min(area.height);
        let px_rows = 2 * rows as usize;
        // Pixel row → θ index, column → φ index (nearest when downsampled).
        let theta_of = |r: usize| (r * nt / px_rows).min(nt - 1);
        let phi_of = |c: usize| (c * np / cols as usize).min(np - 1);
        let val = |it: usize, ip: usize| {
            let v = self
                .values
                .get(it)
                .and_then(|r| r.get(ip))
                .copied()
                .unwrap_or(0.0);
            if max > 0.0 { v / max } else { 0.0 }
        };
        for row in 0..rows as usize {
            for col in 0..cols as usize {
                let ip = phi_of(col);
                let (ta, tb) = (theta_of(2 * row), theta_of(2 * row + 1));
                let top = heat_color(val(ta, ip));
                let bottom = if 2 * row + 1 < px_rows && 2 * row + 1 < 2 * nt {
                    heat_color(val(tb, ip))
                } else {
                    Color::Reset
                };
                let is_cursor = ip == self.cursor.1 && (ta == self.cursor.0 || tb == self.cursor.0);
                for k in 0..cell_w {
                    let x = area.x + col as u16 * cell_w + k;
                    if let Some(c) = buf.cell_mut((x, area.y + row as u16)) {
                        if is_cursor {
                            let bg = if ta == self.cursor.0 { top } else { bottom };
                            c.set_symbol("×").set_fg(Color::Cyan).set_bg(bg);
                        } else {
                            c.set_symbol("▀").set_fg(top).set_bg(bottom);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_blocks_put_upper_pixel_in_fg_and_lower_in_bg() {
        let t = Thumb {
            width: 2,
            height: 2,
            rgb: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]],
        };
        let mut buf = Buffer::empty(Rect::new(0, 0, 2, 1));
        HalfBlocks(&t).render(Rect::new(0, 0, 2, 1), &mut buf);
        let c = &buf[(0, 0)];
        assert_eq!(c.symbol(), "▀");
        assert_eq!(
            (c.fg, c.bg),
            (Color::Rgb(255, 0, 0), Color::Rgb(0, 0, 255)),
            "cell (0,0)"
        );
        let c = &buf[(1, 0)];
        assert_eq!(
            (c.fg, c.bg),
            (Color::Rgb(0, 255, 0), Color::Rgb(9, 9, 9)),
            "cell (1,0)"
        );
    }

    #[test]
    fn heat_grid_marks_the_light_and_scales_to_max() {
        let values = vec![vec![0.0, 1.0], vec![2.0, 4.0]];
        let mut buf = Buffer::empty(Rect::new(0, 0, 4, 1));
        HeatGrid {
            values: &values,
            cursor: (0, 0),
        }
        .render(Rect::new(0, 0, 4, 1), &mut buf);
        assert_eq!(buf[(0, 0)].symbol(), "×", "cursor at θ0 φ0");
        let c = &buf[(2, 0)];
        assert_eq!(c.symbol(), "▀");
        assert_eq!(c.bg, heat_color(1.0), "θ1 φ1 is the maximum");
        assert_eq!(c.fg, heat_color(0.25), "θ0 φ1 = 1/4 of the maximum");
    }

    #[test]
    fn widgets_survive_tiny_and_empty_areas() {
        let t = Thumb {
            width: 0,
            height: 0,
            rgb: vec![],
        };
        let mut buf = Buffer::empty(Rect::new(0, 0, 1, 1));
        HalfBlocks(&t).render(Rect::new(0, 0, 1, 1), &mut buf);
        HeatGrid {
            values: &[],
            cursor: (3, 3),
        }
        .render(Rect::new(0, 0, 1, 1), &mut buf);
        HeatGrid {
            values: &[vec![1.0]],
            cursor: (0, 0),
        }
        .render(Rect::new(0, 0, 0, 0), &mut buf);
    }
}
