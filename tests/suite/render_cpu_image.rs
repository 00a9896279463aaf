//! Float image writers: PNG per docs/formats.md#output-images (linear, 8-bit, rounded, row 0 on top), PFM and
//! `.npy`, all written atomically.
#![allow(clippy::unwrap_used)] // tests may unwrap

use voxmix::render::image::{to_u8, FloatImage};

fn test_image() -> FloatImage {
    // 3×2: row 0 = red, green, blue; row 1 = grey levels probing the rounding.
    FloatImage {
        width: 3,
        height: 2,
        rgba: vec![
            [1.0, 0.0, 0.0, 1.0],
            [0.0, 1.0, 0.0, 1.0],
            [0.0, 0.0, 1.0, 0.5],
            [0.5, 0.25, 2.0, 1.0],
            [-1.0, f32::NAN, 0.501 / 255.0, 1.0],
            [0.499 / 255.0, 254.5 / 255.0, 1.0, 0.0],
        ],
    }
}

#[test]
fn channel_rounding() {
    assert_eq!(to_u8(0.0), 0);
    assert_eq!(to_u8(1.0), 255);
    assert_eq!(to_u8(0.5), 128); // 127.5 rounds half away from zero
    assert_eq!(to_u8(0.25), 64); // 63.75
    assert_eq!(to_u8(2.0), 255);
    assert_eq!(to_u8(-1.0), 0);
    assert_eq!(to_u8(f32::NAN), 0);
    assert_eq!(to_u8(0.501 / 255.0), 1);
    assert_eq!(to_u8(0.499 / 255.0), 0);
}

#[test]
fn png_is_linear_rgb8_row0_top() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.png");
    let img = test_image();
    img.write_png(&path, false).unwrap();
    let back = image::open(&path).unwrap();
    assert_eq!(back.color(), image::ColorType::Rgb8);
    let rgb = back.to_rgb8();
    assert_eq!(rgb.dimensions(), (3, 2));
    assert_eq!(rgb.get_pixel(0, 0).0, [255, 0, 0]);
    assert_eq!(rgb.get_pixel(1, 0).0, [0, 255, 0]);
    assert_eq!(rgb.get_pixel(2, 0).0, [0, 0, 255]);
    assert_eq!(rgb.get_pixel(0, 1).0, [128, 64, 255]);
    assert_eq!(rgb.get_pixel(1, 1).0, [0, 0, 1]);
    assert_eq!(rgb.get_pixel(2, 1).0, [0, 255, 255]);
    let pa = dir.path().join("alpha.png");
    img.write_png(&pa, true).unwrap();
    let a = image::open(&pa).unwrap().to_rgba8();
    assert_eq!(a.get_pixel(2, 0).0, [0, 0, 255, 128]);
}

#[test]
fn failed_write_leaves_no_file_and_names_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("missing_dir").join("out.png");
    let e = test_image()
        .write_png(&path, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing_dir"), "{e}");
    assert!(!path.exists());
    assert!(test_image().write_npy(&path).is_err());
    assert!(test_image().write_pfm(&path).is_err());
}

#[test]
fn pfm_layout() {
    let img = test_image();
    let b = img.pfm_bytes();
    let header = b"PF\n3 2\n-1.0\n";
    assert_eq!(&b[..header.len()], header);
    let data: Vec<f32> = b[header.len()..]
        .chunks(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(data.len(), 3 * 2 * 3);
    // PFM stores the bottom row first: image row 1 comes first.
    assert_eq!(&data[..3], &[0.5, 0.25, 2.0]);
    assert_eq!(&data[9..12], &[1.0, 0.0, 0.0]);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.pfm");
    img.write_pfm(&p).unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), b);
}

#[test]
fn npy_layout() {
    let img = test_image();
    let b = img.npy_bytes();
    assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
    let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
    assert_eq!((10 + hlen) % 64, 0, "data must start 64-byte aligned");
    let header = std::str::from_utf8(&b[10..10 + hlen]).unwrap();
    assert!(
        header.contains("'descr': '<f4'")
            && header.contains("'fortran_order': False")
            && header.contains("'shape': (2, 3, 4)"),
        "{header}"
    );
    assert!(header.ends_with('\n'));
    let data: Vec<f32> = b[10 + hlen..]
        .chunks(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(data.len(), 2 * 3 * 4);
    assert_eq!(&data[..4], &[1.0, 0.0, 0.0, 1.0]); // [0, 0] is the top-left pixel
    assert_eq!(&data[12..16], &[0.5, 0.25, 2.0, 1.0]); // [1, 0]
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.npy");
    img.write_npy(&p).unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), b);
}
