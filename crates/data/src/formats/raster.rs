//! 8/16-bit PNG and JPEG images via the `image` crate: colour images to
//! [`Image`] in [0, 1], and raw 16-bit single-channel maps (disparity).

use std::io::Cursor;
use std::path::Path;

use image::{DynamicImage, ImageFormat, ImageReader};

use crate::error::{read_bytes, write_bytes, DataError, Result};
use crate::sample::Image;

fn decode(path: &Path) -> Result<DynamicImage> {
    let bytes = read_bytes(path)?;
    ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?
        .decode()
        .map_err(|e| DataError::format(path, format!("cannot decode image: {e}")))
}

/// Reads a colour (or grey) PNG/JPEG as RGB in [0, 1]: 8-bit values / 255,
/// 16-bit / 65535, alpha dropped, grey replicated.
pub fn read_image(path: &Path) -> Result<Image> {
    let img = decode(path)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let sixteen = matches!(
        img,
        DynamicImage::ImageLuma16(_) | DynamicImage::ImageLumaA16(_) | DynamicImage::ImageRgb16(_) | DynamicImage::ImageRgba16(_)
    );
    let mut out = Image::zeros(w, h);
    let n = w * h;
    // Plain indexed loops over the raw bytes: this runs for every image
    // loaded, in a crate built at opt-level 1.
    let (r, rest) = out.data.split_at_mut(n);
    let (g, b) = rest.split_at_mut(n);
    if sixteen {
        let raw = img.into_rgb16().into_raw();
        for i in 0..n {
            r[i] = f32::from(raw[3 * i]) / 65535.0;
            g[i] = f32::from(raw[3 * i + 1]) / 65535.0;
            b[i] = f32::from(raw[3 * i + 2]) / 65535.0;
        }
    } else {
        let raw = img.into_rgb8().into_raw();
        for i in 0..n {
            r[i] = f32::from(raw[3 * i]) / 255.0;
            g[i] = f32::from(raw[3 * i + 1]) / 255.0;
            b[i] = f32::from(raw[3 * i + 2]) / 255.0;
        }
    }
    Ok(out)
}

/// Reads a single-channel 16-bit PNG without any scaling: (width, height, values).
pub fn read_png_u16(path: &Path) -> Result<(usize, usize, Vec<u16>)> {
    match decode(path)? {
        DynamicImage::ImageLuma16(img) => {
            let (w, h) = (img.width() as usize, img.height() as usize);
            Ok((w, h, img.into_raw()))
        }
        other => Err(DataError::format(path, format!("expected a 16-bit single-channel PNG, found {:?}", other.color()))),
    }
}

/// 8-bit channel values of an image: round(v · 255), clamped.
pub fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Interleaved 8-bit RGB(A) bytes of an image.
fn interleaved(img: &Image, alpha: bool) -> Vec<u8> {
    let n = img.width * img.height;
    let channels = if alpha { 4 } else { 3 };
    let mut out = Vec::with_capacity(n * channels);
    for i in 0..n {
        for c in 0..3 {
            out.push(to_u8(img.data[c * n + i]));
        }
        if alpha {
            out.push(255);
        }
    }
    out
}

/// Encodes an image as 8-bit PNG, RGB or RGBA (opaque alpha).
pub fn encode_png(img: &Image, alpha: bool) -> Vec<u8> {
    let (w, h) = (img.width as u32, img.height as u32);
    let dynamic = if alpha {
        DynamicImage::ImageRgba8(image::RgbaImage::from_raw(w, h, interleaved(img, true)).expect("size"))
    } else {
        DynamicImage::ImageRgb8(image::RgbImage::from_raw(w, h, interleaved(img, false)).expect("size"))
    };
    let mut out = Vec::new();
    dynamic.write_to(&mut Cursor::new(&mut out), ImageFormat::Png).expect("PNG encoding to memory");
    out
}

/// Writes an 8-bit PNG (RGB, or RGBA with opaque alpha).
pub fn write_png(path: &Path, img: &Image, alpha: bool) -> Result<()> {
    write_bytes(path, &encode_png(img, alpha))
}

/// Writes a JPEG of the given quality (1–100).
pub fn write_jpeg(path: &Path, img: &Image, quality: u8) -> Result<()> {
    let rgb = image::RgbImage::from_raw(img.width as u32, img.height as u32, interleaved(img, false)).expect("size");
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .encode_image(&rgb)
        .map_err(|e| DataError::format(path, format!("cannot encode JPEG: {e}")))?;
    write_bytes(path, &out)
}

/// Writes a single-channel 16-bit PNG.
pub fn write_png_u16(path: &Path, width: usize, height: usize, data: &[u16]) -> Result<()> {
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(width as u32, height as u32, data.to_vec())
        .expect("16-bit PNG size");
    let mut out = Vec::new();
    DynamicImage::ImageLuma16(img).write_to(&mut Cursor::new(&mut out), ImageFormat::Png).expect("PNG encoding to memory");
    write_bytes(path, &out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: usize, h: usize) -> Image {
        let mut img = Image::zeros(w, h);
        for y in 0..h {
            for x in 0..w {
                *img.at_mut(0, x, y) = x as f32 / w as f32;
                *img.at_mut(1, x, y) = y as f32 / h as f32;
                *img.at_mut(2, x, y) = ((x * 7 + y * 13) % 17) as f32 / 16.0;
            }
        }
        img
    }

    fn quantised(img: &Image) -> Image {
        Image { data: img.data.iter().map(|&v| f32::from(to_u8(v)) / 255.0).collect(), ..img.clone() }
    }

    #[test]
    fn png_8_bit_round_trips_to_8_bit_rounding_with_and_without_alpha() {
        let dir = tempfile::tempdir().unwrap();
        let img = gradient(9, 6);
        for alpha in [false, true] {
            let p = dir.path().join(format!("a{alpha}.png"));
            write_png(&p, &img, alpha).unwrap();
            assert_eq!(read_image(&p).unwrap(), quantised(&img));
        }
    }

    #[test]
    fn png_16_bit_colour_is_scaled_by_65535() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c16.png");
        let raw: Vec<u16> = vec![0, 65535, 32768, 1000, 2000, 3000];
        let buf = image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_raw(2, 1, raw.clone()).unwrap();
        DynamicImage::ImageRgb16(buf).save(&p).unwrap();
        let img = read_image(&p).unwrap();
        assert_eq!((img.width, img.height), (2, 1));
        assert_eq!(img.at(0, 0, 0), 0.0);
        assert_eq!(img.at(1, 0, 0), 1.0);
        assert!((img.at(2, 1, 0) - 3000.0 / 65535.0).abs() < 1e-7);
    }

    #[test]
    fn png_16_bit_single_channel_is_raw() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.png");
        let data: Vec<u16> = (0..12).map(|i| i * 5000 + 7).collect();
        write_png_u16(&p, 4, 3, &data).unwrap();
        assert_eq!(read_png_u16(&p).unwrap(), (4, 3, data));
        // An 8-bit colour PNG is not a disparity map.
        let c = dir.path().join("c.png");
        write_png(&c, &gradient(2, 2), false).unwrap();
        assert!(read_png_u16(&c).unwrap_err().to_string().contains("c.png"));
    }

    #[test]
    fn jpeg_is_close_but_lossy() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.jpg");
        let img = gradient(32, 24);
        write_jpeg(&p, &img, 95).unwrap();
        let back = read_image(&p).unwrap();
        let mean = back.data.iter().zip(&img.data).map(|(a, b)| (a - b).abs()).sum::<f32>() / img.data.len() as f32;
        assert!(mean < 0.03, "mean abs error {mean}");
    }

    #[test]
    fn missing_and_corrupt_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(read_image(&dir.path().join("x.png")), Err(DataError::MissingFile { .. })));
        let bad = dir.path().join("bad.png");
        std::fs::write(&bad, b"\x89PNG\r\n\x1a\nrubbish").unwrap();
        assert!(read_image(&bad).unwrap_err().to_string().contains("bad.png"));
    }
}
