//! COLMAP's binary format (little endian): `cameras.bin`, `images.bin`, `points3D.bin`.

use super::*;

/// Little-endian cursor over a whole file, with errors naming the file and byte offset.
struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        let Some(end) = end else {
            return Err(RenderError::dataset(
                self.path,
                None,
                format!(
                    "truncated: {what} needs {n} bytes at byte offset {}, the file has {}",
                    self.pos,
                    self.data.len()
                ),
            ));
        };
        let out = &self.data[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, what)?);
        Ok(out)
    }

    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.array::<1>(what)?[0])
    }

    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }

    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    fn f64(&mut self, what: &str) -> Result<f64> {
        let v = f64::from_le_bytes(self.array(what)?);
        if !v.is_finite() {
            return Err(self.error(format!("{what} is not finite ({v})")));
        }
        Ok(v)
    }

    fn f64s<const N: usize>(&mut self, what: &str) -> Result<[f64; N]> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64(what)?;
        }
        Ok(out)
    }

    /// A count followed by records of at least `min_record` bytes: the count, and a capacity
    /// bounded by what the rest of the file can hold.
    fn count(&mut self, what: &str, min_record: usize) -> Result<(u64, usize)> {
        let n = self.u64(what)?;
        let room = (self.data.len() - self.pos) / min_record.max(1);
        Ok((n, usize::try_from(n).unwrap_or(usize::MAX).min(room)))
    }

    /// A NUL-terminated UTF-8 string.
    fn cstring(&mut self, what: &str) -> Result<String> {
        let rest = &self.data[self.pos..];
        let Some(len) = rest.iter().position(|&b| b == 0) else {
            return Err(self.error(format!("truncated: {what} has no terminating NUL")));
        };
        let s = std::str::from_utf8(&rest[..len])
            .map_err(|_| self.error(format!("{what} is not UTF-8")))?
            .to_owned();
        self.pos += len + 1;
        Ok(s)
    }

    fn error(&self, message: String) -> RenderError {
        RenderError::dataset(
            self.path,
            None,
            format!("at byte offset {}: {message}", self.pos),
        )
    }

    fn finish(&self) -> Result<()> {
        if self.pos != self.data.len() {
            return Err(self.error(format!(
                "{} trailing bytes after the last record",
                self.data.len() - self.pos
            )));
        }
        Ok(())
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| RenderError::io(path, e))
}

pub(super) fn binary_cameras(path: &Path) -> Result<Vec<ColmapCamera>> {
    let data = read_bytes(path)?;
    let mut r = Reader {
        data: &data,
        pos: 0,
        path,
    };
    let (n, cap) = r.count("the number of cameras", 48)?;
    let mut out: Vec<ColmapCamera> = Vec::with_capacity(cap);
    let mut seen = HashSet::new();
    for _ in 0..n {
        let id = r.u32("CAMERA_ID")?;
        let model_id = r.i32("MODEL_ID")?;
        let model = CameraModel::from_id(model_id)
            .ok_or_else(|| r.error(format!("camera {id}: unknown camera model id {model_id}")))?;
        let width = r.u64("WIDTH")?;
        let height = r.u64("HEIGHT")?;
        let params = (0..model.num_params())
            .map(|_| r.f64("PARAMS"))
            .collect::<Result<Vec<_>>>()?;
        if !seen.insert(id) {
            return Err(r.error(format!("camera {id} is listed twice")));
        }
        out.push(ColmapCamera {
            id,
            model,
            width,
            height,
            params,
        });
    }
    r.finish()?;
    Ok(out)
}

pub(super) fn binary_images(
    path: &Path,
    cameras: &HashMap<u32, usize>,
) -> Result<Vec<ColmapImage>> {
    let data = read_bytes(path)?;
    let mut r = Reader {
        data: &data,
        pos: 0,
        path,
    };
    let (n, cap) = r.count("the number of images", 73)?;
    let mut out = Vec::with_capacity(cap);
    let mut seen = HashSet::new();
    for _ in 0..n {
        let id = r.u32("IMAGE_ID")?;
        let qvec = r.f64s::<4>("QVEC")?;
        let tvec = r.f64s::<3>("TVEC")?;
        let camera_id = r.u32("CAMERA_ID")?;
        if !cameras.contains_key(&camera_id) {
            return Err(r.error(format!(
                "image {id} refers to camera {camera_id}, which is not in cameras.bin"
            )));
        }
        if !seen.insert(id) {
            return Err(r.error(format!("image {id} is listed twice")));
        }
        let name = r.cstring("NAME")?;
        let (np, cap) = r.count("the number of 2D points", 24)?;
        let mut points2d = Vec::with_capacity(cap);
        for _ in 0..np {
            let xy = r.f64s::<2>("POINTS2D")?;
            let id3 = r.u64("POINT3D_ID")?;
            points2d.push(ColmapPoint2D {
                xy,
                point3d_id: (id3 != u64::MAX).then_some(id3),
            });
        }
        out.push(ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name,
            points2d,
        });
    }
    r.finish()?;
    Ok(out)
}

pub(super) fn binary_points(path: &Path) -> Result<Vec<ColmapPoint3D>> {
    let data = read_bytes(path)?;
    let mut r = Reader {
        data: &data,
        pos: 0,
        path,
    };
    let (n, cap) = r.count("the number of points", 51)?;
    let mut out = Vec::with_capacity(cap);
    for _ in 0..n {
        let id = r.u64("POINT3D_ID")?;
        let xyz = r.f64s::<3>("XYZ")?;
        let rgb = [r.u8("R")?, r.u8("G")?, r.u8("B")?];
        let error = r.f64("ERROR")?;
        let (nt, cap) = r.count("the track length", 8)?;
        let mut track = Vec::with_capacity(cap);
        for _ in 0..nt {
            track.push((r.u32("IMAGE_ID")?, r.u32("POINT2D_IDX")?));
        }
        out.push(ColmapPoint3D {
            id,
            xyz,
            rgb,
            error,
            track,
        });
    }
    r.finish()?;
    Ok(out)
}

fn put_f64s(buf: &mut Vec<u8>, values: &[f64]) {
    for v in values {
        buf.extend_from_slice(&v.to_le_bytes());
    }
}

/// Write a binary model (`cameras.bin`, `images.bin`, `points3D.bin`) into `dir` (created if
/// needed), byte for byte in COLMAP's little-endian layout.
///
/// Errors: a camera with the wrong number of parameters, an image name that the format
/// cannot hold ([`RenderError::Value`]); I/O ([`RenderError::Io`]).
pub fn write_binary(
    dir: &Path,
    cameras: &[ColmapCamera],
    images: &[ColmapImage],
    points: &[ColmapPoint3D],
) -> Result<()> {
    check_params(cameras)?;
    for (i, img) in images.iter().enumerate() {
        check_name(i, &img.name, true)?;
    }
    create_dir(dir)?;
    let mut b = Vec::new();
    b.extend_from_slice(&(cameras.len() as u64).to_le_bytes());
    for c in cameras {
        b.extend_from_slice(&c.id.to_le_bytes());
        b.extend_from_slice(&c.model.id().to_le_bytes());
        b.extend_from_slice(&c.width.to_le_bytes());
        b.extend_from_slice(&c.height.to_le_bytes());
        put_f64s(&mut b, &c.params);
    }
    write_file(&dir.join("cameras.bin"), &b)?;

    let mut b = Vec::new();
    b.extend_from_slice(&(images.len() as u64).to_le_bytes());
    for img in images {
        b.extend_from_slice(&img.id.to_le_bytes());
        put_f64s(&mut b, &img.qvec);
        put_f64s(&mut b, &img.tvec);
        b.extend_from_slice(&img.camera_id.to_le_bytes());
        b.extend_from_slice(img.name.as_bytes());
        b.push(0);
        b.extend_from_slice(&(img.points2d.len() as u64).to_le_bytes());
        for p in &img.points2d {
            put_f64s(&mut b, &p.xy);
            b.extend_from_slice(&p.point3d_id.unwrap_or(u64::MAX).to_le_bytes());
        }
    }
    write_file(&dir.join("images.bin"), &b)?;

    let mut b = Vec::new();
    b.extend_from_slice(&(points.len() as u64).to_le_bytes());
    for p in points {
        b.extend_from_slice(&p.id.to_le_bytes());
        put_f64s(&mut b, &p.xyz);
        b.extend_from_slice(&p.rgb);
        put_f64s(&mut b, &[p.error]);
        b.extend_from_slice(&(p.track.len() as u64).to_le_bytes());
        for (img, idx) in &p.track {
            b.extend_from_slice(&img.to_le_bytes());
            b.extend_from_slice(&idx.to_le_bytes());
        }
    }
    write_file(&dir.join("points3D.bin"), &b)
}
