//! 8/16-bit PNG and JPEG images via the `image` crate: colour images to
//! [`Image`] in [0, 1], and raw 16-bit single-channel maps (disparity).
//!
//! Headers are untrusted: the size an image claims is read and checked
//! (against [`MAX_IMAGE_PIXELS`], against what the file's bytes can decode
//! to, and against what the caller expects) before any pixel is decoded.

use std::io::{BufRead, Cursor, Seek};
use std::path::Path;

use image::{ColorType, DynamicImage, ImageDecoder, ImageFormat, ImageReader, Limits};

use crate::error::{read_bytes, write_bytes, DataError, Result};
use crate::sample::Image;

/// The most pixels (width × height) an image may claim: 64 Mpx, e.g.
/// 8192×8192, above any camera of the datasets and most photo cameras.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 26;

/// The most decoded bytes an image may claim per byte of its file. DEFLATE
/// (PNG, EXR's ZIP) cannot expand more than 1032:1, EXR's PXR24 1376:1, and
/// baseline JPEG about 512:1; a header claiming more than its data can hold
/// is corrupt or hostile.
pub const MAX_EXPANSION: u64 = 2048;

/// Checks what a header claims: at most [`MAX_IMAGE_PIXELS`], and at most
/// [`MAX_EXPANSION`] decoded bytes per byte of the `file_len`-byte file.
pub fn check_claimed_size(path: &Path, width: u64, height: u64, decoded_bytes: u64, file_len: u64) -> Result<()> {
    if width.saturating_mul(height) > MAX_IMAGE_PIXELS {
        return Err(DataError::ImageTooLarge { path: path.to_path_buf(), width, height, limit: MAX_IMAGE_PIXELS });
    }
    if decoded_bytes > MAX_EXPANSION.saturating_mul(file_len) {
        return Err(DataError::format(
            path,
            format!(
                "the header claims {width}×{height} pixels ({decoded_bytes} bytes decoded), more than a {file_len}-byte file can hold \
                 (at most {MAX_EXPANSION} decoded bytes per file byte): truncated or corrupt"
            ),
        ));
    }
    Ok(())
}

/// A decoder of the image in `reader` whose claimed size passed
/// [`check_claimed_size`] and `check(width, height)`; nothing decoded yet.
fn checked_decoder<'a, R: BufRead + Seek + 'a>(
    reader: R,
    file_len: u64,
    path: &Path,
    check: impl FnOnce(usize, usize) -> Result<()>,
) -> Result<impl ImageDecoder + 'a> {
    let mut reader = ImageReader::new(reader).with_guessed_format().map_err(|e| DataError::io(path, e))?;
    if reader.format().is_none() {
        return Err(DataError::format(path, "not a PNG or JPEG image (unrecognised header)"));
    }
    // Our own checks below bound the output; the crate's allocation limit
    // stays as a backstop for the decoders' working memory.
    let mut limits = Limits::no_limits();
    limits.max_alloc = Some(16 * MAX_IMAGE_PIXELS);
    reader.limits(limits);
    let decoder = reader.into_decoder().map_err(|e| DataError::format(path, format!("cannot read image header: {e}")))?;
    let (w, h) = decoder.dimensions();
    check_claimed_size(path, u64::from(w), u64::from(h), decoder.total_bytes(), file_len)?;
    check(w as usize, h as usize)?;
    Ok(decoder)
}

/// Width and height of an image file from its header, checked as
/// [`check_claimed_size`] does (nothing decoded, only the header read).
pub fn image_dimensions(path: &Path) -> Result<(usize, usize)> {
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let len = file.metadata().map_err(|e| DataError::io(path, e))?.len();
    let mut size = (0, 0);
    checked_decoder(std::io::BufReader::new(file), len, path, |w, h| {
        size = (w, h);
        Ok(())
    })?;
    Ok(size)
}

fn decode_checked(bytes: &[u8], path: &Path, check: impl FnOnce(usize, usize) -> Result<()>) -> Result<DynamicImage> {
    let decoder = checked_decoder(Cursor::new(bytes), bytes.len() as u64, path, check)?;
    DynamicImage::from_decoder(decoder).map_err(|e| DataError::format(path, format!("cannot decode image: {e}")))
}

/// Reads a colour (or grey) PNG/JPEG as RGB in [0, 1]: 8-bit values / 255,
/// 16-bit / 65535, alpha dropped, grey replicated.
pub fn read_image(path: &Path) -> Result<Image> {
    read_image_checked(path, |_, _| Ok(()))
}

/// As [`read_image`], calling `check(width, height)` on the header's size
/// before decoding (to compare it with a depth map or a reference image).
pub fn read_image_checked(path: &Path, check: impl FnOnce(usize, usize) -> Result<()>) -> Result<Image> {
    decode_image_checked(&read_bytes(path)?, path, check)
}

/// Decodes PNG/JPEG bytes as [`read_image`] does; `path` only names the
/// file in errors.
pub fn decode_image(bytes: &[u8], path: &Path) -> Result<Image> {
    decode_image_checked(bytes, path, |_, _| Ok(()))
}

/// As [`decode_image`], with `check(width, height)` run on the header's size
/// before decoding.
pub fn decode_image_checked(bytes: &[u8], path: &Path, check: impl FnOnce(usize, usize) -> Result<()>) -> Result<Image> {
    let img = decode_checked(bytes, path, check)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let sixteen = matches!(img, DynamicImage::ImageLuma16(_) | DynamicImage::ImageLumaA16(_) | DynamicImage::ImageRgb16(_) | DynamicImage::ImageRgba16(_));
    let mut out = Image::zeros(w, h);
    let n = w * h;
    // Interleaved pixels into the three planes, zipped (no bounds checks):
    // this runs for every image loaded.
    let (r, rest) = out.data.split_at_mut(n);
    let (g, b) = rest.split_at_mut(n);
    let planes = r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut());
    if sixteen {
        let raw = img.into_rgb16().into_raw();
        for (px, ((r, g), b)) in raw.chunks_exact(3).zip(planes) {
            (*r, *g, *b) = (f32::from(px[0]) / 65535.0, f32::from(px[1]) / 65535.0, f32::from(px[2]) / 65535.0);
        }
    } else {
        let raw = img.into_rgb8().into_raw();
        for (px, ((r, g), b)) in raw.chunks_exact(3).zip(planes) {
            (*r, *g, *b) = (f32::from(px[0]) / 255.0, f32::from(px[1]) / 255.0, f32::from(px[2]) / 255.0);
        }
    }
    Ok(out)
}

/// Reads a single-channel 16-bit PNG without any scaling: (width, height, values).
pub fn read_png_u16(path: &Path) -> Result<(usize, usize, Vec<u16>)> {
    read_png_u16_checked(path, |_, _| Ok(()))
}

/// As [`read_png_u16`], with `check(width, height)` run on the header's size
/// before decoding.
pub fn read_png_u16_checked(path: &Path, check: impl FnOnce(usize, usize) -> Result<()>) -> Result<(usize, usize, Vec<u16>)> {
    decode_png_u16_checked(&read_bytes(path)?, path, check)
}

/// Decodes a single-channel 16-bit PNG as [`read_png_u16`] does.
pub fn decode_png_u16(bytes: &[u8], path: &Path) -> Result<(usize, usize, Vec<u16>)> {
    decode_png_u16_checked(bytes, path, |_, _| Ok(()))
}

/// As [`decode_png_u16`], with `check(width, height)` run on the header's
/// size before decoding.
pub fn decode_png_u16_checked(bytes: &[u8], path: &Path, check: impl FnOnce(usize, usize) -> Result<()>) -> Result<(usize, usize, Vec<u16>)> {
    let decoder = checked_decoder(Cursor::new(bytes), bytes.len() as u64, path, check)?;
    // The pixel type is in the header too: refuse before decoding.
    if decoder.color_type() != ColorType::L16 {
        return Err(DataError::format(path, format!("expected a 16-bit single-channel PNG, found {:?}", decoder.color_type())));
    }
    match DynamicImage::from_decoder(decoder).map_err(|e| DataError::format(path, format!("cannot decode image: {e}")))? {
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
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(width as u32, height as u32, data.to_vec()).expect("16-bit PNG size");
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

    /// CRC-32 of PNG chunks (bitwise: tests only).
    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in bytes {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }

    /// A PNG whose IHDR claims `w × h` (CRC fixed up), data of a 4×3 image.
    fn png_claiming(w: u32, h: u32) -> Vec<u8> {
        let mut bytes = encode_png(&gradient(4, 3), false);
        // Signature (8), IHDR length (4), "IHDR" (4), width, height.
        bytes[16..20].copy_from_slice(&w.to_be_bytes());
        bytes[20..24].copy_from_slice(&h.to_be_bytes());
        let crc = crc32(&bytes[12..29]);
        bytes[29..33].copy_from_slice(&crc.to_be_bytes());
        bytes
    }

    /// A JPEG whose frame header claims `w × h`, data of a 32×24 image.
    fn jpeg_claiming(dir: &Path, w: u16, h: u16) -> std::path::PathBuf {
        let p = dir.join("claim.jpg");
        write_jpeg(&p, &gradient(32, 24), 90).unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        let sof = bytes.windows(2).position(|m| m == [0xFF, 0xC0]).expect("baseline JPEG");
        bytes[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
        bytes[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
        std::fs::write(&p, &bytes).unwrap();
        p
    }

    #[test]
    fn image_headers_are_checked_before_decoding() {
        let dir = tempfile::tempdir().unwrap();
        // Beyond the pixel limit, and far beyond what the file's bytes can hold.
        for (w, h) in [(100_000, 100_000), (4000, 4000), (1, 1 << 30)] {
            let p = dir.path().join(format!("claim{w}x{h}.png"));
            std::fs::write(&p, png_claiming(w, h)).unwrap();
            let msg = read_image(&p).unwrap_err().to_string();
            assert!(msg.contains(&p.display().to_string()) && msg.contains(&format!("{w}×{h}")), "{msg}");
            let msg = crate::datasets::image_size(&p).unwrap_err().to_string();
            assert!(msg.contains(&format!("{w}×{h}")), "{msg}");
        }
        let p = jpeg_claiming(dir.path(), 12000, 9000);
        let msg = read_image(&p).unwrap_err().to_string();
        assert!(msg.contains("claim.jpg") && msg.contains("12000×9000"), "{msg}");
        // The valid original still reads.
        std::fs::write(dir.path().join("ok.png"), png_claiming(4, 3)).unwrap();
        assert_eq!(crate::datasets::image_size(&dir.path().join("ok.png")).unwrap(), (4, 3));
        assert_eq!(read_image(&dir.path().join("ok.png")).unwrap().width, 4);
    }
}
