//! Pictures people look at: depth drawn with the turbo colour map and a scale bar in metres,
//! and a contact sheet of a focal stack.

use image::{Rgb, RgbImage};

/// The turbo colour map at `x` in [0, 1] (polynomial approximation of Google's turbo).
#[must_use]
#[expect(
    clippy::many_single_char_names,
    reason = "x and r, g, b are the formula's names"
)]
pub fn turbo(x: f32) -> [u8; 3] {
    let x = x.clamp(0.0, 1.0);
    let (x2, x3) = (x * x, x * x * x);
    let (x4, x5) = (x2 * x2, x2 * x3);
    let poly = |c: [f32; 6]| c[0] + c[1] * x + c[2] * x2 + c[3] * x3 + c[4] * x4 + c[5] * x5;
    let r = poly([
        0.135_721_38,
        4.615_392_6,
        -42.660_32,
        132.131_08,
        -152.942_4,
        59.286_38,
    ]);
    let g = poly([
        0.091_402_61,
        2.194_188_4,
        4.842_966_6,
        -14.185_033,
        4.277_298_6,
        2.829_566,
    ]);
    let b = poly([
        0.106_673_3,
        12.641_946,
        -60.582_05,
        110.362_77,
        -89.903_11,
        27.348_25,
    ]);
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "clamped to [0, 255] first"
    )]
    let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [q(r), q(g), q(b)]
}

/// 3×5 pixel glyphs for the scale bar labels.
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b111, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        '.' => [0b000, 0b000, 0b000, 0b000, 0b010],
        'm' => [0b000, 0b000, 0b111, 0b111, 0b101],
        '-' => [0b000, 0b000, 0b111, 0b000, 0b000],
        '+' => [0b000, 0b010, 0b111, 0b010, 0b000],
        '%' => [0b101, 0b001, 0b010, 0b100, 0b101],
        _ => [0; 5],
    }
}

/// Draws `text` with its top-left corner at (x, y), each font pixel `scale` pixels wide.
pub fn draw_text(img: &mut RgbImage, x: u32, y: u32, text: &str, scale: u32, colour: [u8; 3]) {
    for (i, c) in text.chars().enumerate() {
        let g = glyph(c);
        let ox = x + u32::try_from(i).unwrap_or(0) * 4 * scale;
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3u32 {
                if bits & (0b100 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let px = ox + col * scale + dx;
                            let py = y + u32::try_from(row).unwrap_or(0) * scale + dy;
                            if px < img.width() && py < img.height() {
                                img.put_pixel(px, py, Rgb(colour));
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Depth (metres, row-major) → turbo picture with a scale bar on the right. Invalid pixels
/// (0 or non-finite) are black. `range_m` fixes the colour scale; `None` uses the data's
/// 2nd–98th percentiles.
#[must_use]
pub fn depth_picture(
    depth_m: &[f32],
    width: u32,
    height: u32,
    range_m: Option<(f32, f32)>,
) -> RgbImage {
    let (lo, hi) = range_m.unwrap_or_else(|| percentile_range(depth_m));
    let hi = if hi > lo { hi } else { lo + 1.0 };
    let bar_w = 60u32;
    let mut img = RgbImage::from_pixel(width + bar_w, height.max(60), Rgb([255, 255, 255]));
    for y in 0..height {
        for x in 0..width {
            let d = depth_m[(y * width + x) as usize];
            let c = if d.is_finite() && d > 0.0 {
                turbo((d - lo) / (hi - lo))
            } else {
                [0, 0, 0]
            };
            img.put_pixel(x, y, Rgb(c));
        }
    }
    // Scale bar: near (top) to far (bottom), with labels at both ends and the middle.
    let (x0, y0, y1) = (width + 6, 6u32, height.max(60) - 6);
    let y_mid = y0.midpoint(y1);
    for y in y0..y1 {
        #[expect(clippy::cast_precision_loss, reason = "small pixel counts")]
        let t = (y - y0) as f32 / (y1 - y0).max(1) as f32;
        for x in x0..x0 + 12 {
            img.put_pixel(x, y, Rgb(turbo(t)));
        }
    }
    let black = [0, 0, 0];
    let mid = lo.midpoint(hi);
    draw_text(&mut img, x0 + 15, y0, &format!("{lo:.2}m"), 2, black);
    draw_text(
        &mut img,
        x0 + 15,
        y_mid - 5,
        &format!("{mid:.2}m"),
        2,
        black,
    );
    draw_text(&mut img, x0 + 15, y1 - 10, &format!("{hi:.2}m"), 2, black);
    img
}

/// Signed relative depth error `(d − t) / t` as a picture: blue where the depth reads too
/// near, red too far, white right, saturating at ±50 %; black where either has no depth; a
/// scale bar on the right.
#[must_use]
pub fn error_picture(depth_m: &[f32], truth_m: &[f32], width: u32, height: u32) -> RgbImage {
    let valid = |v: f32| v.is_finite() && v > 0.0;
    let colour = |e: f32| {
        let t = (e / 0.5).clamp(-1.0, 1.0);
        #[expect(
            clippy::cast_possible_truncation,
            clippy::cast_sign_loss,
            reason = "0..=255 by construction"
        )]
        let fade = |x: f32| (255.0 * (1.0 - x.abs())).round() as u8;
        if t < 0.0 {
            [fade(t), fade(t), 255]
        } else {
            [255, fade(t), fade(t)]
        }
    };
    let bar_w = 70u32;
    let mut img = RgbImage::from_pixel(width + bar_w, height.max(60), Rgb([255, 255, 255]));
    for y in 0..height {
        for x in 0..width {
            let i = (y * width + x) as usize;
            let (d, t) = (depth_m[i], truth_m[i]);
            let c = if valid(d) && valid(t) {
                colour((d - t) / t)
            } else {
                [0, 0, 0]
            };
            img.put_pixel(x, y, Rgb(c));
        }
    }
    let (x0, y0, y1) = (width + 6, 6u32, height.max(60) - 6);
    for y in y0..y1 {
        #[expect(clippy::cast_precision_loss, reason = "small pixel counts")]
        let t = (y - y0) as f32 / (y1 - y0).max(1) as f32;
        for x in x0..x0 + 12 {
            img.put_pixel(x, y, Rgb(colour(t - 0.5)));
        }
    }
    let black = [0, 0, 0];
    draw_text(&mut img, x0 + 15, y0, "-50%", 2, black);
    draw_text(&mut img, x0 + 15, y0.midpoint(y1) - 5, "0%", 2, black);
    draw_text(&mut img, x0 + 15, y1 - 10, "+50%", 2, black);
    img
}

/// 2nd and 98th percentiles of the valid values.
#[must_use]
pub fn percentile_range(depth_m: &[f32]) -> (f32, f32) {
    let mut v: Vec<f32> = depth_m
        .iter()
        .copied()
        .filter(|d| d.is_finite() && *d > 0.0)
        .collect();
    if v.is_empty() {
        return (0.0, 1.0);
    }
    v.sort_unstable_by(f32::total_cmp);
    let at = |p: usize| v[(v.len() - 1) * p / 100];
    (at(2), at(98))
}

/// A grid of downscaled slices (RGB24, `width × height`, rows packed), labelled with their
/// focus values.
#[must_use]
pub fn contact_sheet(slices: &[&[u8]], focus: &[i32], width: u32, height: u32) -> RgbImage {
    let n = u32::try_from(slices.len()).unwrap_or(0).max(1);
    let mut cols = 1;
    while cols * cols < n {
        cols += 1;
    }
    let rows = n.div_ceil(cols);
    let scale = (width / 160).max(1);
    let (tw, th) = (width / scale, height / scale);
    let mut sheet =
        RgbImage::from_pixel(cols * (tw + 4) + 4, rows * (th + 4) + 4, Rgb([32, 32, 32]));
    for (i, s) in slices.iter().enumerate() {
        let i = u32::try_from(i).unwrap_or(0);
        let (ox, oy) = (4 + (i % cols) * (tw + 4), 4 + (i / cols) * (th + 4));
        for y in 0..th {
            for x in 0..tw {
                let o = (((y * scale) * width + x * scale) * 3) as usize;
                if let Some(p) = s.get(o..o + 3) {
                    sheet.put_pixel(ox + x, oy + y, Rgb([p[0], p[1], p[2]]));
                }
            }
        }
        if let Some(f) = focus.get(i as usize) {
            draw_text(&mut sheet, ox + 2, oy + 2, &f.to_string(), 2, [255, 255, 0]);
        }
    }
    sheet
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::files::{create_private_dir, save_png_private};

    #[test]
    fn the_error_picture_colours_near_far_and_missing_and_labels_its_scale() {
        // Truth 2 m; depth reads 1 m (−50 %), 3 m (+50 %), 2 m, none.
        let truth = [2.0_f32; 4];
        let depth = [1.0_f32, 3.0, 2.0, 0.0];
        let img = error_picture(&depth, &truth, 4, 1);
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 255]);
        assert_eq!(img.get_pixel(1, 0).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(2, 0).0, [255, 255, 255]);
        assert_eq!(img.get_pixel(3, 0).0, [0, 0, 0]);
        // Every character of the labels has a glyph (none draws as blank).
        for c in "-+%0.5m".chars() {
            assert_ne!(glyph(c), [0; 5], "{c:?} has no glyph");
        }
    }

    #[test]
    fn turbo_runs_from_dark_blue_through_green_to_dark_red() {
        let lo = turbo(0.1);
        let mid = turbo(0.5);
        let hi = turbo(1.0);
        assert!(lo[2] > lo[0] && lo[2] > lo[1], "{lo:?}");
        assert!(mid[1] > 180, "{mid:?}");
        assert!(hi[0] > hi[1] && hi[0] > hi[2], "{hi:?}");
    }

    #[test]
    fn depth_picture_marks_invalid_black_and_has_a_bar() {
        let d = [0.0f32, 1.0, 2.0, 3.0];
        let img = depth_picture(&d, 2, 2, Some((1.0, 3.0)));
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0]);
        assert_ne!(img.get_pixel(1, 0).0, img.get_pixel(1, 1).0);
        assert_eq!(img.width(), 62);
    }

    #[test]
    fn pictures_are_written_owner_only() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("focusd-pictures-{}", std::process::id()));
        create_private_dir(&dir.join("a")).unwrap();
        let p = dir.join("a/x.png");
        save_png_private(&RgbImage::new(2, 2), &p).unwrap();
        assert_eq!(
            std::fs::metadata(&p).unwrap().permissions().mode() & 0o777,
            0o600
        );
        let d = std::fs::metadata(dir.join("a"))
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(d, 0o700);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn contact_sheet_places_every_slice() {
        let a = vec![255u8; 160 * 120 * 3];
        let b = vec![0u8; 160 * 120 * 3];
        let sheet = contact_sheet(&[&a, &b], &[0, 250], 160, 120);
        assert_eq!(sheet.width(), 2 * 164 + 4);
        assert_eq!(sheet.get_pixel(100, 100).0, [255, 255, 255]);
        assert_eq!(sheet.get_pixel(168 + 100, 100).0, [0, 0, 0]);
    }
}
