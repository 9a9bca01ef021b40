//! NRRD reader: attached (.nrrd) or detached (.nhdr with `data file:`) data,
//! raw or gzip encoding, 3-D scalar volumes (2-D read as one slice) and 4-D
//! volumes with a leading RGB axis of 3 `uchar`s.
//!
//! Every field is checked as strictly as the NIfTI header: unknown or
//! duplicate fields, missing required fields, bad sizes, non-positive
//! spacings and malformed vectors are errors, and the payload size is checked
//! against the byte limit before anything is allocated.
//!
//! World coordinates are converted to RAS+ mm (the NIfTI convention, so a
//! label map saved as NIfTI lines up in other tools): LPS and LAS spaces have
//! their x (and y) axes negated; other spaces are taken as given.

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use glam::{DMat4, DVec3, DVec4};

use super::decode::{self, ElemType};
use super::{max_bytes, Result, Volume, VolumeError};

const FORMAT: &str = "NRRD";
/// A header longer than this is not a header (a binary file, or no blank line).
const MAX_HEADER_BYTES: u64 = 1 << 20;

/// Reads an NRRD file, with the payload limit [`max_bytes`].
pub fn read(path: &Path) -> Result<Volume> {
    read_with_limit(path, max_bytes())
}

/// [`read`] with an explicit payload limit in bytes.
pub fn read_with_limit(path: &Path, limit_bytes: u64) -> Result<Volume> {
    let (header, header_len) = read_header(path)?;
    let h = interpret(path, &header)?;
    let memory = h.elem.memory_dtype(false);
    let (_, need) = decode::payload_size(h.dims, h.channels, h.elem, memory, limit_bytes)?;

    let (data_path, start) = match &header.data_file {
        Some(name) => (detached_path(path, name)?, 0),
        None => (path.to_path_buf(), header_len),
    };
    let bytes = read_data(&data_path, start, &header, need)?;
    let p = data_path.display().to_string();
    let data = decode::decode(bytes, h.elem, h.big_endian, None, &p, FORMAT)?;
    Volume::new(h.dims, h.spacing_mm, h.world_from_voxel, h.channels, data)
}

/// Raw header fields (values still text), at most once each.
#[derive(Debug, Default)]
struct Header {
    dimension: Option<String>,
    r#type: Option<String>,
    encoding: Option<String>,
    endian: Option<String>,
    sizes: Option<String>,
    spacings: Option<String>,
    space: Option<String>,
    space_dimension: Option<String>,
    space_directions: Option<String>,
    space_origin: Option<String>,
    data_file: Option<String>,
    line_skip: Option<String>,
    byte_skip: Option<String>,
}

fn format_err(path: &Path, reason: impl Into<String>) -> VolumeError {
    VolumeError::Format {
        path: path.display().to_string(),
        format: FORMAT,
        reason: reason.into(),
    }
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> VolumeError + '_ {
    move |e| VolumeError::Io {
        path: path.display().to_string(),
        source: e,
    }
}

/// Reads the header lines up to the blank line (or the end of a detached
/// header). Returns the fields and the header length in bytes.
fn read_header(path: &Path) -> Result<(Header, u64)> {
    let file = File::open(path).map_err(io_err(path))?;
    let mut reader = BufReader::new(file).take(MAX_HEADER_BYTES);
    let mut header = Header::default();
    let mut consumed = 0u64;
    let mut line = Vec::new();
    let mut first = true;
    let mut ended = false;
    loop {
        line.clear();
        let n = reader.read_until(b'\n', &mut line).map_err(io_err(path))?;
        if n == 0 {
            break;
        }
        consumed += n as u64;
        if line.last() != Some(&b'\n') && consumed >= MAX_HEADER_BYTES {
            return Err(format_err(
                path,
                format!("no end of header (blank line) within the first {MAX_HEADER_BYTES} bytes"),
            ));
        }
        let text = String::from_utf8_lossy(&line);
        let text = text.trim_end_matches(['\n', '\r']);
        if first {
            first = false;
            let ok = text.len() == 8
                && text.starts_with("NRRD000")
                && matches!(text.as_bytes()[7], b'1'..=b'5');
            if !ok {
                return Err(format_err(
                    path,
                    format!(
                        "bad magic {:?}: the first line must be NRRD0001 to NRRD0005",
                        text.chars().take(16).collect::<String>()
                    ),
                ));
            }
            continue;
        }
        if text.is_empty() {
            ended = true;
            break;
        }
        parse_line(path, text, &mut header)?;
    }
    if first {
        return Err(format_err(path, "empty file"));
    }
    if !ended && header.data_file.is_none() {
        return Err(format_err(
            path,
            "the header has no blank line before the data and no 'data file' field",
        ));
    }
    Ok((header, consumed))
}

fn parse_line(path: &Path, text: &str, h: &mut Header) -> Result<()> {
    if text.starts_with('#') {
        return Ok(());
    }
    let (field_sep, kv_sep) = (text.find(": "), text.find(":="));
    if let Some(k) = kv_sep {
        if field_sep.is_none_or(|f| k < f) {
            return Ok(()); // key/value pair: free-form metadata we do not use
        }
    }
    let Some(sep) = field_sep else {
        return Err(format_err(path, format!("malformed header line {text:?}")));
    };
    let name = text[..sep].to_ascii_lowercase().replace(' ', "");
    let value = text[sep + 2..].trim().to_string();
    let slot = match name.as_str() {
        "dimension" => &mut h.dimension,
        "type" => &mut h.r#type,
        "encoding" => &mut h.encoding,
        "endian" => &mut h.endian,
        "sizes" => &mut h.sizes,
        "spacings" => &mut h.spacings,
        "space" => &mut h.space,
        "spacedimension" => &mut h.space_dimension,
        "spacedirections" => &mut h.space_directions,
        "spaceorigin" => &mut h.space_origin,
        "datafile" => &mut h.data_file,
        "lineskip" => &mut h.line_skip,
        "byteskip" => &mut h.byte_skip,
        // Valid NRRD fields that do not affect how volpaint reads the data.
        "blocksize" | "content" | "min" | "max" | "oldmin" | "oldmax" | "sampleunits"
        | "thicknesses" | "axismins" | "axismaxs" | "centers" | "centerings" | "labels"
        | "units" | "kinds" | "spaceunits" | "measurementframe" | "number" => return Ok(()),
        _ => {
            return Err(format_err(
                path,
                format!("unknown field {:?}", &text[..sep]),
            ))
        }
    };
    if slot.is_some() {
        return Err(format_err(
            path,
            format!("field {:?} appears twice", &text[..sep]),
        ));
    }
    *slot = Some(value);
    Ok(())
}

/// The validated meaning of a header.
struct Interpreted {
    elem: ElemType,
    big_endian: bool,
    dims: [usize; 3],
    channels: usize,
    spacing_mm: [f32; 3],
    world_from_voxel: DMat4,
}

fn required<'a>(path: &Path, v: &'a Option<String>, name: &str) -> Result<&'a str> {
    v.as_deref()
        .ok_or_else(|| format_err(path, format!("missing required field '{name}'")))
}

fn elem_type(name: &str) -> Result<ElemType> {
    let n = name.to_ascii_lowercase();
    Ok(match n.as_str() {
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => ElemType::U8,
        "signed char" | "int8" | "int8_t" => ElemType::I8,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
            ElemType::I16
        }
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => ElemType::U16,
        "int" | "signed int" | "int32" | "int32_t" => ElemType::I32,
        "uint" | "unsigned int" | "uint32" | "uint32_t" => ElemType::U32,
        "float" => ElemType::F32,
        "double" => ElemType::F64,
        _ => return Err(VolumeError::UnsupportedDtype(format!("NRRD type {name:?}"))),
    })
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Encoding {
    Raw,
    Gzip,
}

fn encoding(path: &Path, h: &Header) -> Result<Encoding> {
    let e = required(path, &h.encoding, "encoding")?.to_ascii_lowercase();
    match e.as_str() {
        "raw" => Ok(Encoding::Raw),
        "gzip" | "gz" => Ok(Encoding::Gzip),
        "bzip2" | "bz2" | "ascii" | "text" | "txt" | "hex" | "zrl" => Err(format_err(
            path,
            format!("encoding {e:?} is not supported (only raw and gzip)"),
        )),
        _ => Err(format_err(path, format!("unknown encoding {e:?}"))),
    }
}

/// Parses "(x,y,z)" with `n` components.
fn parse_vector(path: &Path, field: &str, text: &str, n: usize) -> Result<Vec<f64>> {
    let bad = || format_err(path, format!("{field}: malformed vector {text:?}"));
    let inner = text
        .trim()
        .strip_prefix('(')
        .and_then(|t| t.strip_suffix(')'))
        .ok_or_else(bad)?;
    let v: Vec<f64> = inner
        .split(',')
        .map(|c| c.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| bad())?;
    if v.len() != n || !v.iter().all(|x| x.is_finite()) {
        return Err(bad());
    }
    Ok(v)
}

/// Splits a "(..) (..) none" list into its entries.
fn split_vectors(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut depth = 0;
    for ch in text.chars() {
        match ch {
            '(' => {
                depth += 1;
                cur.push(ch);
            }
            ')' => {
                depth -= 1;
                cur.push(ch);
            }
            c if c.is_whitespace() && depth == 0 => {
                if !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
            }
            c => cur.push(c),
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// Sign flips from the header's space to RAS.
fn space_to_ras(path: &Path, space: &str) -> Result<DVec3> {
    Ok(match space.to_ascii_lowercase().as_str() {
        "right-anterior-superior" | "ras" => DVec3::new(1.0, 1.0, 1.0),
        "left-anterior-superior" | "las" => DVec3::new(-1.0, 1.0, 1.0),
        "left-posterior-superior" | "lps" => DVec3::new(-1.0, -1.0, 1.0),
        "scanner-xyz" | "3d-right-handed" | "3d-left-handed" => DVec3::ONE,
        other => {
            return Err(format_err(
                path,
                format!("space {other:?} is not a supported 3-D space"),
            ))
        }
    })
}

fn interpret(path: &Path, h: &Header) -> Result<Interpreted> {
    let elem = elem_type(required(path, &h.r#type, "type")?)?;
    encoding(path, h)?; // validated here, used when reading the data
    let dimension: usize = {
        let d = required(path, &h.dimension, "dimension")?;
        d.parse()
            .ok()
            .filter(|n| (1..=16).contains(n))
            .ok_or_else(|| format_err(path, format!("dimension {d:?} must be 1 to 16")))?
    };
    let sizes_text = required(path, &h.sizes, "sizes")?;
    let sizes_raw: Vec<&str> = sizes_text.split_whitespace().collect();
    if sizes_raw.len() != dimension {
        return Err(format_err(
            path,
            format!(
                "sizes has {} entries but dimension is {dimension}",
                sizes_raw.len()
            ),
        ));
    }
    let mut sizes = Vec::with_capacity(dimension);
    for s in &sizes_raw {
        match s.parse::<i128>() {
            Ok(v) if v >= 1 => {
                sizes.push(usize::try_from(v).map_err(|_| VolumeError::BadDims {
                    dims: vec![],
                    reason: format!("size {v} overflows"),
                })?)
            }
            _ => {
                return Err(VolumeError::BadDims {
                    dims: sizes_raw.iter().map(|s| s.parse().unwrap_or(0)).collect(),
                    reason: format!("size {s:?} is not a positive integer"),
                })
            }
        }
    }
    let big_endian = if elem.size_bytes() > 1 {
        match required(path, &h.endian, "endian")?
            .to_ascii_lowercase()
            .as_str()
        {
            "little" => false,
            "big" => true,
            e => {
                return Err(format_err(
                    path,
                    format!("endian {e:?} must be little or big"),
                ))
            }
        }
    } else {
        false
    };

    // Which axes are spatial, and whether a leading axis holds colour.
    let (spatial, channels): (Vec<usize>, usize) = match dimension {
        2 => (vec![0, 1], 1),
        3 => (vec![0, 1, 2], 1),
        4 if sizes[0] == 3 => {
            if elem != ElemType::U8 {
                return Err(VolumeError::UnsupportedDtype(format!(
                    "a leading axis of 3 (RGB) needs type uchar, not {:?}",
                    h.r#type.as_deref().unwrap_or("")
                )));
            }
            (vec![1, 2, 3], 3)
        }
        4 if sizes[0] == 1 => (vec![1, 2, 3], 1),
        4 => {
            return Err(format_err(
                path,
                format!(
                    "4-D data with a leading axis of {}: only a leading RGB axis of 3 is supported",
                    sizes[0]
                ),
            ))
        }
        d => {
            return Err(format_err(
                path,
                format!("{d}-D data is not supported (2-D, 3-D, or 4-D with a leading RGB axis)"),
            ))
        }
    };
    let dims = [
        sizes[spatial[0]],
        sizes[spatial[1]],
        spatial.get(2).map_or(1, |&a| sizes[a]),
    ];

    let space_dim = match (&h.space, &h.space_dimension) {
        (Some(_), Some(_)) => {
            return Err(format_err(path, "both 'space' and 'space dimension' given"));
        }
        (Some(_), None) => Some(3),
        (None, Some(d)) => Some(
            d.parse::<usize>()
                .ok()
                .filter(|&n| n == 3)
                .ok_or_else(|| format_err(path, format!("space dimension {d:?} must be 3")))?,
        ),
        (None, None) => None,
    };
    let flip = match &h.space {
        Some(s) => space_to_ras(path, s)?,
        None => DVec3::ONE,
    };

    let origin = match &h.space_origin {
        Some(o) => {
            if space_dim.is_none() {
                return Err(format_err(path, "'space origin' given without 'space'"));
            }
            DVec3::from_slice(&parse_vector(path, "space origin", o, 3)?)
        }
        None => DVec3::ZERO,
    };

    let mut columns: Vec<DVec3> = Vec::with_capacity(3);
    if let Some(dirs) = &h.space_directions {
        if space_dim.is_none() {
            return Err(format_err(path, "'space directions' given without 'space'"));
        }
        let entries = split_vectors(dirs);
        if entries.len() != dimension {
            return Err(format_err(
                path,
                format!(
                    "space directions has {} entries but dimension is {dimension}",
                    entries.len()
                ),
            ));
        }
        for (axis, e) in entries.iter().enumerate() {
            let is_spatial = spatial.contains(&axis);
            match (e.as_str(), is_spatial) {
                ("none", false) => {}
                ("none", true) => {
                    return Err(format_err(
                        path,
                        format!("space directions: spatial axis {axis} has no direction"),
                    ))
                }
                (_, false) => {
                    return Err(format_err(
                        path,
                        format!("space directions: non-spatial axis {axis} must be 'none'"),
                    ))
                }
                (v, true) => columns.push(DVec3::from_slice(&parse_vector(
                    path,
                    "space directions",
                    v,
                    3,
                )?)),
            }
        }
        if h.spacings.is_some() {
            return Err(format_err(
                path,
                "both 'spacings' and 'space directions' given",
            ));
        }
    } else if let Some(sp) = &h.spacings {
        let values: Vec<&str> = sp.split_whitespace().collect();
        if values.len() != dimension {
            return Err(format_err(
                path,
                format!(
                    "spacings has {} entries but dimension is {dimension}",
                    values.len()
                ),
            ));
        }
        for (i, &axis) in spatial.iter().enumerate() {
            let s: f64 = values[axis].parse().unwrap_or(f64::NAN);
            if !(s.is_finite() && s > 0.0) {
                return Err(format_err(
                    path,
                    format!(
                        "spacings: axis {axis} has spacing {:?}; it must be finite and > 0",
                        values[axis]
                    ),
                ));
            }
            let mut c = DVec3::ZERO;
            c[i] = s;
            columns.push(c);
        }
    } else {
        tracing::warn!(
            "{}: no spacings or space directions; assuming 1 mm voxels",
            path.display()
        );
        columns = (0..spatial.len()).map(|i| DVec3::AXES[i]).collect();
    }
    if columns.len() == 2 {
        // A single slice: a unit normal completes the frame.
        let n = columns[0].cross(columns[1]).normalize_or_zero();
        columns.push(if n == DVec3::ZERO { DVec3::Z } else { n });
    }
    let spacing = [
        columns[0].length(),
        columns[1].length(),
        columns[2].length(),
    ];
    if !spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(VolumeError::BadSpacing { spacing });
    }
    let world_from_voxel = DMat4::from_cols(
        (columns[0] * flip).extend(0.0),
        (columns[1] * flip).extend(0.0),
        (columns[2] * flip).extend(0.0),
        DVec4::from(((origin * flip), 1.0)),
    );
    let det = world_from_voxel.determinant();
    if !det.is_finite() || det.abs() < 1e-12 {
        return Err(VolumeError::BadAffine(format!(
            "{}: space directions are degenerate (determinant {det})",
            path.display()
        )));
    }
    Ok(Interpreted {
        elem,
        big_endian,
        dims,
        channels,
        spacing_mm: spacing.map(|s| s as f32),
        world_from_voxel,
    })
}

/// The data file of a detached header, relative to the header's folder.
fn detached_path(path: &Path, name: &str) -> Result<PathBuf> {
    let tokens: Vec<&str> = name.split_whitespace().collect();
    if name.eq_ignore_ascii_case("list") || tokens.len() > 1 {
        return Err(format_err(
            path,
            format!("data file {name:?}: only a single data file is supported"),
        ));
    }
    let p = Path::new(name);
    Ok(if p.is_absolute() {
        p.to_path_buf()
    } else {
        path.parent().unwrap_or(Path::new(".")).join(p)
    })
}

/// Reads `need` payload bytes from `data_path`, starting at byte `start`,
/// after the header's line skip and byte skip.
fn read_data(data_path: &Path, start: u64, h: &Header, need: u64) -> Result<Vec<u8>> {
    let path_for_errors = data_path;
    let err = io_err(path_for_errors);
    let enc = encoding(data_path, h)?;
    let line_skip: u64 = match &h.line_skip {
        Some(s) => s
            .parse()
            .map_err(|_| format_err(data_path, format!("line skip {s:?} must be ≥ 0")))?,
        None => 0,
    };
    let byte_skip: i64 = match &h.byte_skip {
        Some(s) => s
            .parse()
            .ok()
            .filter(|&b: &i64| b >= -1)
            .ok_or_else(|| format_err(data_path, format!("byte skip {s:?} must be ≥ -1")))?,
        None => 0,
    };
    let mut file = File::open(data_path).map_err(&err)?;
    let len = file.metadata().map_err(&err)?.len();
    let p = data_path.display().to_string();

    if byte_skip == -1 {
        // The data are the last `need` bytes of the file (raw only).
        if enc != Encoding::Raw {
            return Err(format_err(data_path, "byte skip -1 needs raw encoding"));
        }
        if len < need {
            return Err(VolumeError::Truncated {
                path: p,
                expected: need,
                found: len,
            });
        }
        file.seek(SeekFrom::Start(len - need)).map_err(&err)?;
        return read_exactly(&mut BufReader::new(file), need, true, &p, false);
    }

    file.seek(SeekFrom::Start(start.min(len))).map_err(&err)?;
    let mut reader = BufReader::new(file);
    let mut offset = start;
    let mut line = Vec::new();
    for _ in 0..line_skip {
        line.clear();
        let n = (&mut reader)
            .take(MAX_HEADER_BYTES)
            .read_until(b'\n', &mut line)
            .map_err(&err)?;
        if n == 0 {
            return Err(format_err(
                data_path,
                format!("line skip {line_skip} runs past the end of the file"),
            ));
        }
        offset += n as u64;
    }
    match enc {
        Encoding::Raw => {
            let data_start = offset.saturating_add(byte_skip as u64);
            if data_start > len {
                return Err(format_err(
                    data_path,
                    format!("byte skip {byte_skip} is past the end of the file ({len} bytes)"),
                ));
            }
            if len - data_start < need {
                return Err(VolumeError::Truncated {
                    path: p,
                    expected: need,
                    found: len - data_start,
                });
            }
            decode::skip(&mut reader, byte_skip as u64).map_err(&err)?;
            read_exactly(&mut reader, need, true, &p, false)
        }
        Encoding::Gzip => {
            if !decode::is_gzip(reader.fill_buf().map_err(&err)?) {
                return Err(format_err(
                    data_path,
                    "encoding is gzip but the data do not start with the gzip magic bytes",
                ));
            }
            // Teem applies the byte skip to the decompressed data.
            let mut gz = flate2::bufread::MultiGzDecoder::new(reader);
            let skipped = decode::skip(&mut gz, byte_skip as u64)
                .map_err(|e| decode::stream_error(&p, FORMAT, true, e))?;
            if skipped < byte_skip as u64 {
                return Err(format_err(
                    data_path,
                    format!("byte skip {byte_skip} is past the end of the decompressed data"),
                ));
            }
            let bytes = read_exactly(&mut gz, need, false, &p, true)?;
            decode::verify_gzip_tail(&mut gz, &p, FORMAT)?;
            Ok(bytes)
        }
    }
}

fn read_exactly<R: Read>(
    r: &mut R,
    need: u64,
    known_available: bool,
    p: &str,
    gzip: bool,
) -> Result<Vec<u8>> {
    let bytes = decode::read_up_to(r, need, known_available)
        .map_err(|e| decode::stream_error(p, FORMAT, gzip, e))?;
    if (bytes.len() as u64) < need {
        return Err(VolumeError::Truncated {
            path: p.to_string(),
            expected: need,
            found: bytes.len() as u64,
        });
    }
    Ok(bytes)
}
