//! COLMAP's text format: `cameras.txt`, `images.txt`, `points3D.txt`.

use super::*;

fn is_skipped(line: &str) -> bool {
    let l = line.trim();
    l.is_empty() || l.starts_with('#')
}

fn parse_tok<T: std::str::FromStr>(path: &Path, line: usize, tok: &str, what: &str) -> Result<T> {
    tok.parse().map_err(|_| {
        RenderError::dataset(
            path,
            Some(line),
            format!("{what}: expected an integer, got {tok:?}"),
        )
    })
}

fn parse_f64(path: &Path, line: usize, tok: &str) -> Result<f64> {
    Ok(text::floats(path, line, tok, Some(1))?[0])
}

/// The first `n` whitespace-separated fields of `line` and the rest (trimmed).
fn split_fields(line: &str, n: usize) -> (Vec<&str>, &str) {
    let mut fields = Vec::with_capacity(n);
    let mut rest = line.trim_start();
    while fields.len() < n && !rest.is_empty() {
        let end = rest.find(char::is_whitespace).unwrap_or(rest.len());
        fields.push(&rest[..end]);
        rest = rest[end..].trim_start();
    }
    (fields, rest.trim_end())
}

pub(super) fn text_cameras(
    path: &Path,
    lines: &mut HashMap<u32, usize>,
) -> Result<Vec<ColmapCamera>> {
    let content = text::read(path)?;
    let mut out = Vec::new();
    for (i, line) in content.lines().enumerate() {
        let n = i + 1;
        if is_skipped(line) {
            continue;
        }
        let (f, rest) = split_fields(line, 4);
        if f.len() < 4 {
            return Err(RenderError::dataset(
                path,
                Some(n),
                "expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]",
            ));
        }
        let id: u32 = parse_tok(path, n, f[0], "CAMERA_ID")?;
        let model = CameraModel::from_name(f[1]).ok_or_else(|| {
            RenderError::dataset(path, Some(n), format!("unknown camera model {:?}", f[1]))
        })?;
        let width = parse_tok(path, n, f[2], "WIDTH")?;
        let height = parse_tok(path, n, f[3], "HEIGHT")?;
        let params = text::floats(path, n, rest, None)?;
        if params.len() != model.num_params() {
            return Err(RenderError::dataset(
                path,
                Some(n),
                format!(
                    "camera model {} takes {} parameters, got {}",
                    model.name(),
                    model.num_params(),
                    params.len()
                ),
            ));
        }
        if let Some(first) = lines.insert(id, n) {
            return Err(RenderError::dataset(
                path,
                Some(n),
                format!("camera {id} is listed twice (first on line {first})"),
            ));
        }
        out.push(ColmapCamera {
            id,
            model,
            width,
            height,
            params,
        });
    }
    Ok(out)
}

pub(super) fn text_images(
    path: &Path,
    cameras: &HashMap<u32, usize>,
    lines: &mut HashMap<u32, usize>,
) -> Result<Vec<ColmapImage>> {
    let content = text::read(path)?;
    let all: Vec<&str> = content.lines().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < all.len() {
        if is_skipped(all[i]) {
            i += 1;
            continue;
        }
        let n = i + 1;
        let (f, name) = split_fields(all[i], 9);
        if f.len() < 9 || name.is_empty() {
            return Err(RenderError::dataset(
                path,
                Some(n),
                "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME",
            ));
        }
        let id: u32 = parse_tok(path, n, f[0], "IMAGE_ID")?;
        let pose = text::floats(path, n, &f[1..8].join(" "), Some(7))?;
        let camera_id: u32 = parse_tok(path, n, f[8], "CAMERA_ID")?;
        if !cameras.contains_key(&camera_id) {
            return Err(RenderError::dataset(
                path,
                Some(n),
                format!("image {id} refers to camera {camera_id}, which is not in cameras.txt"),
            ));
        }
        if let Some(first) = lines.insert(id, n) {
            return Err(RenderError::dataset(
                path,
                Some(n),
                format!("image {id} is listed twice (first on line {first})"),
            ));
        }
        // The second line of the entry holds the 2D points; it may be empty or absent at
        // the end of the file.
        let points_line = all.get(i + 1).copied().unwrap_or("");
        let points2d = text_points2d(path, n + 1, points_line)?;
        out.push(ColmapImage {
            id,
            qvec: [pose[0], pose[1], pose[2], pose[3]],
            tvec: [pose[4], pose[5], pose[6]],
            camera_id,
            name: name.to_owned(),
            points2d,
        });
        i += 2;
    }
    Ok(out)
}

fn text_points2d(path: &Path, n: usize, line: &str) -> Result<Vec<ColmapPoint2D>> {
    let toks: Vec<&str> = line.split_whitespace().collect();
    if toks.len() % 3 != 0 {
        return Err(RenderError::dataset(
            path,
            Some(n),
            format!(
                "expected POINTS2D[] as (X, Y, POINT3D_ID) triples, got {} numbers",
                toks.len()
            ),
        ));
    }
    toks.chunks_exact(3)
        .map(|t| {
            let id: i64 = parse_tok(path, n, t[2], "POINT3D_ID")?;
            let point3d_id = match id {
                -1 => None,
                id => Some(u64::try_from(id).map_err(|_| {
                    RenderError::dataset(path, Some(n), format!("invalid POINT3D_ID {id}"))
                })?),
            };
            Ok(ColmapPoint2D {
                xy: [parse_f64(path, n, t[0])?, parse_f64(path, n, t[1])?],
                point3d_id,
            })
        })
        .collect()
}

pub(super) fn text_points(path: &Path) -> Result<Vec<ColmapPoint3D>> {
    let content = text::read(path)?;
    let mut out = Vec::new();
    for (i, line) in content.lines().enumerate() {
        let n = i + 1;
        if is_skipped(line) {
            continue;
        }
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() < 8 || (toks.len() - 8) % 2 != 0 {
            return Err(RenderError::dataset(
                path,
                Some(n),
                "expected POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX) pairs",
            ));
        }
        let id = parse_tok(path, n, toks[0], "POINT3D_ID")?;
        let xyz = text::floats(path, n, &toks[1..4].join(" "), Some(3))?;
        let mut rgb = [0u8; 3];
        for (c, tok) in rgb.iter_mut().zip(&toks[4..7]) {
            *c = parse_tok(path, n, tok, "R, G, B (0-255)")?;
        }
        let error = parse_f64(path, n, toks[7])?;
        let track = toks[8..]
            .chunks_exact(2)
            .map(|p| {
                Ok((
                    parse_tok(path, n, p[0], "IMAGE_ID")?,
                    parse_tok(path, n, p[1], "POINT2D_IDX")?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        out.push(ColmapPoint3D {
            id,
            xyz: [xyz[0], xyz[1], xyz[2]],
            rgb,
            error,
            track,
        });
    }
    Ok(out)
}

/// Write a text model (`cameras.txt`, `images.txt`, `points3D.txt`, with COLMAP's comment
/// headers) into `dir` (created if needed). Numbers are written in full precision, so the
/// text and binary forms of a model read back identically.
///
/// Errors: a camera with the wrong number of parameters, an image name that the format
/// cannot hold ([`RenderError::Value`]); I/O ([`RenderError::Io`]).
pub fn write_text(
    dir: &Path,
    cameras: &[ColmapCamera],
    images: &[ColmapImage],
    points: &[ColmapPoint3D],
) -> Result<()> {
    check_params(cameras)?;
    for (i, img) in images.iter().enumerate() {
        check_name(i, &img.name, false)?;
    }
    create_dir(dir)?;
    // `write!` into a String cannot fail; the results are ignored.
    let mut s = String::new();
    s += "# Camera list with one line of data per camera:\n";
    s += "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n";
    let _ = writeln!(s, "# Number of cameras: {}", cameras.len());
    for c in cameras {
        let _ = write!(s, "{} {} {} {}", c.id, c.model.name(), c.width, c.height);
        for p in &c.params {
            let _ = write!(s, " {p:?}");
        }
        s.push('\n');
    }
    write_file(&dir.join("cameras.txt"), s.as_bytes())?;

    let observations: usize = images
        .iter()
        .map(|i| i.points2d.iter().filter(|p| p.point3d_id.is_some()).count())
        .sum();
    let mean = if images.is_empty() {
        0.0
    } else {
        observations as f64 / images.len() as f64
    };
    let mut s = String::new();
    s += "# Image list with two lines of data per image:\n";
    s += "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n";
    s += "#   POINTS2D[] as (X, Y, POINT3D_ID)\n";
    let _ = writeln!(
        s,
        "# Number of images: {}, mean observations per image: {mean}",
        images.len()
    );
    for img in images {
        let [qw, qx, qy, qz] = img.qvec;
        let [tx, ty, tz] = img.tvec;
        let _ = writeln!(
            s,
            "{} {qw:?} {qx:?} {qy:?} {qz:?} {tx:?} {ty:?} {tz:?} {} {}",
            img.id, img.camera_id, img.name
        );
        let pts: Vec<String> = img
            .points2d
            .iter()
            .map(|p| {
                let id = p
                    .point3d_id
                    .map_or_else(|| "-1".to_owned(), |v| v.to_string());
                format!("{:?} {:?} {id}", p.xy[0], p.xy[1])
            })
            .collect();
        s += &pts.join(" ");
        s.push('\n');
    }
    write_file(&dir.join("images.txt"), s.as_bytes())?;

    let track_len: usize = points.iter().map(|p| p.track.len()).sum();
    let mean = if points.is_empty() {
        0.0
    } else {
        track_len as f64 / points.len() as f64
    };
    let mut s = String::new();
    s += "# 3D point list with one line of data per point:\n";
    s += "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n";
    let _ = writeln!(
        s,
        "# Number of points: {}, mean track length: {mean}",
        points.len()
    );
    for p in points {
        let [x, y, z] = p.xyz;
        let [r, g, b] = p.rgb;
        let _ = write!(s, "{} {x:?} {y:?} {z:?} {r} {g} {b} {:?}", p.id, p.error);
        for (img, idx) in &p.track {
            let _ = write!(s, " {img} {idx}");
        }
        s.push('\n');
    }
    write_file(&dir.join("points3D.txt"), s.as_bytes())
}
