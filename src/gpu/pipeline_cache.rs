//! One `VkPipelineCache` per context, kept on disk between runs.
//!
//! Every pipeline of a context (compute passes, the ray caster's graphics
//! pipelines) is built through [`GpuContext::pipeline_cache`], so a POST
//! pipeline whose first build costs seconds is cheap on the next start.
//! The file lives in the user's cache folder, one per adapter:
//! `pipelines-<vendor>-<device>-<pipelineCacheUUID>.bin`. A new driver
//! changes the UUID (Vulkan's own contract) and therefore the file name, and
//! the Vulkan header inside is checked again before the data reaches the
//! driver. Our own wrapper (magic, length, CRC-32) keeps a truncated or
//! corrupted file away from drivers, which only promise to reject data whose
//! header does not match.
//!
//! Writes are atomic (temporary file in the same folder, then rename), so
//! processes that share the folder never read half a file, and a save first
//! merges in what the file holds by then (another context or process may
//! have added pipelines), so the last writer keeps everyone's. The cache
//! is saved after any pipeline build that took long (a viewer killed later
//! still keeps it) and when the context is dropped.
//!
//! [`GpuContext::pipeline_cache`]: super::GpuContext::pipeline_cache

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Duration;

use ash::vk;

use super::context::{vk_err, GpuError};

/// Environment variable: `off` disables the on-disk pipeline cache, any
/// other non-empty value names the folder to keep it in. Explicit
/// [`PipelineCacheLocation::Off`] / [`PipelineCacheLocation::Dir`] options
/// take precedence.
pub const PIPELINE_CACHE_ENV: &str = "VOLPAINT_PIPELINE_CACHE";

/// Where a context keeps its pipeline cache file.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum PipelineCacheLocation {
    /// [`PIPELINE_CACHE_ENV`] when set, else the user's cache folder
    /// (`$XDG_CACHE_HOME/volpaint`, `~/Library/Caches/volpaint`,
    /// `%LOCALAPPDATA%\volpaint`).
    #[default]
    User,
    /// An in-memory cache only (shared by the context's pipelines, never
    /// read or written on disk).
    Off,
    /// This folder.
    Dir(PathBuf),
}

impl PipelineCacheLocation {
    /// The folder to use, or `None` for no file.
    pub fn folder(&self) -> Option<PathBuf> {
        match self {
            PipelineCacheLocation::Off => None,
            PipelineCacheLocation::Dir(dir) => Some(dir.clone()),
            PipelineCacheLocation::User => match std::env::var_os(PIPELINE_CACHE_ENV) {
                Some(v) if v == "off" || v == "0" => None,
                Some(v) if !v.is_empty() => Some(PathBuf::from(v)),
                _ => dirs::cache_dir().map(|d| d.join("volpaint")),
            },
        }
    }
}

/// What identifies pipeline data as usable by one driver on one device:
/// the fields of Vulkan's pipeline-cache header (version one).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DriverKey {
    pub vendor_id: u32,
    pub device_id: u32,
    pub pipeline_cache_uuid: [u8; vk::UUID_SIZE],
}

/// Vulkan's `VkPipelineCacheHeaderVersionOne`: length, version, vendor,
/// device, UUID.
const VULKAN_HEADER_BYTES: usize = 16 + vk::UUID_SIZE;

impl DriverKey {
    pub fn file_name(&self) -> String {
        let uuid: String = self
            .pipeline_cache_uuid
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        format!(
            "pipelines-{:04x}-{:04x}-{uuid}.bin",
            self.vendor_id, self.device_id
        )
    }

    /// Whether `data` starts with a version-one header for this driver.
    fn matches(&self, data: &[u8]) -> bool {
        if data.len() < VULKAN_HEADER_BYTES {
            return false;
        }
        let word = |i: usize| u32::from_le_bytes(data[i * 4..i * 4 + 4].try_into().unwrap());
        let header_bytes = word(0) as usize;
        header_bytes >= VULKAN_HEADER_BYTES
            && header_bytes <= data.len()
            && word(1) == vk::PipelineCacheHeaderVersion::ONE.as_raw() as u32
            && word(2) == self.vendor_id
            && word(3) == self.device_id
            && data[16..VULKAN_HEADER_BYTES] == self.pipeline_cache_uuid
    }
}

/// Why a cache file was not used (it is then rebuilt; never a user error).
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum CacheFileError {
    #[error("not a volpaint pipeline cache (bad magic or version)")]
    NotACacheFile,
    #[error("truncated: {found} of {expected} bytes")]
    Truncated { expected: usize, found: usize },
    #[error("checksum mismatch (file corrupted)")]
    Checksum,
    #[error("made by another driver or device")]
    OtherDriver,
}

const MAGIC: &[u8; 4] = b"VPPC";
const FORMAT_VERSION: u32 = 1;
/// magic, format version, data length (u64), CRC-32 of the data.
const WRAPPER_BYTES: usize = 4 + 4 + 8 + 4;
/// Files past this are not read (a cache is a few MiB at most).
const MAX_FILE_BYTES: u64 = 512 << 20;
/// A pipeline build at least this slow saves the cache at once.
const SAVE_AFTER_BUILD: Duration = Duration::from_millis(500);

/// The on-disk form of the driver's `data`.
pub fn encode(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(WRAPPER_BYTES + data.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(data.len() as u64).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(data).to_le_bytes());
    out.extend_from_slice(data);
    out
}

/// The driver data inside a file written by [`encode`], checked against
/// `key` before any of it reaches the driver.
pub fn decode<'a>(file: &'a [u8], key: &DriverKey) -> Result<&'a [u8], CacheFileError> {
    if file.len() < WRAPPER_BYTES
        || &file[..4] != MAGIC
        || file[4..8] != FORMAT_VERSION.to_le_bytes()
    {
        return Err(CacheFileError::NotACacheFile);
    }
    let expected = u64::from_le_bytes(file[8..16].try_into().unwrap());
    let data = &file[WRAPPER_BYTES..];
    if data.len() as u64 != expected {
        return Err(CacheFileError::Truncated {
            expected: usize::try_from(expected).unwrap_or(usize::MAX),
            found: data.len(),
        });
    }
    if crc32fast::hash(data).to_le_bytes() != file[16..20] {
        return Err(CacheFileError::Checksum);
    }
    if !key.matches(data) {
        return Err(CacheFileError::OtherDriver);
    }
    Ok(data)
}

/// What a context's pipeline cache did so far.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PipelineCacheStats {
    /// The cache file, when one is kept.
    pub file: Option<PathBuf>,
    /// Bytes of driver data loaded from it at start-up (0: none or unusable).
    pub loaded_bytes: usize,
    /// Pipelines built through the cache by this context.
    pub pipelines_built: u32,
    /// Their total build time.
    pub build_seconds: f64,
    /// Compute-pipeline requests answered by an already-built pipeline of
    /// this context (no driver call).
    pub pipelines_reused: u64,
    /// Bytes the driver holds now; a driver that keeps nothing across runs
    /// (lavapipe 22) reports only its header.
    pub driver_bytes: usize,
}

impl PipelineCacheStats {
    /// Whether the driver puts compiled pipelines into the cache at all.
    pub fn driver_keeps_pipelines(&self) -> bool {
        self.driver_bytes > VULKAN_HEADER_BYTES
    }
}

/// Owned by the context, destroyed by it before the device.
pub(crate) struct PipelineCache {
    handle: vk::PipelineCache,
    file: Option<PathBuf>,
    key: DriverKey,
    loaded_bytes: usize,
    /// CRC of what the file holds now, to skip rewriting the same bytes;
    /// the lock also keeps one save at a time per context.
    saved_crc: Mutex<Option<u32>>,
    builds: AtomicU32,
    build_micros: AtomicU64,
}

impl PipelineCache {
    /// Creates the cache, seeded from the file when it is valid. File
    /// problems are logged and give an empty cache; only Vulkan errors fail.
    pub(crate) fn create(
        device: &ash::Device,
        key: DriverKey,
        location: &PipelineCacheLocation,
    ) -> Result<Self, GpuError> {
        let file = location.folder().map(|d| d.join(key.file_name()));
        let bytes = file.as_deref().and_then(read_file);
        let data = bytes.as_deref().and_then(|bytes| {
            let path = file.as_deref().unwrap_or(Path::new(""));
            decode(bytes, &key)
                .inspect_err(|e| {
                    tracing::info!("pipeline cache {}: {e}; rebuilding", path.display())
                })
                .ok()
        });
        let initial = data.unwrap_or(&[]);
        let info = vk::PipelineCacheCreateInfo::default().initial_data(initial);
        // SAFETY: the initial data carries a header this driver wrote for
        // this device (checked above), or is empty.
        let handle = unsafe { device.create_pipeline_cache(&info, None) }
            .map_err(vk_err("vkCreatePipelineCache"))?;
        if let Some(path) = &file {
            tracing::debug!(
                "pipeline cache {}: {} bytes loaded",
                path.display(),
                initial.len()
            );
        }
        Ok(PipelineCache {
            handle,
            file,
            key,
            loaded_bytes: initial.len(),
            saved_crc: Mutex::new(data.map(crc32fast::hash)),
            builds: AtomicU32::new(0),
            build_micros: AtomicU64::new(0),
        })
    }

    pub(crate) fn handle(&self) -> vk::PipelineCache {
        self.handle
    }

    /// Counts one build; a slow one saves the cache right away.
    pub(crate) fn record_build(&self, device: &ash::Device, name: &str, elapsed: Duration) {
        self.builds.fetch_add(1, Ordering::Relaxed);
        self.build_micros
            .fetch_add(elapsed.as_micros() as u64, Ordering::Relaxed);
        tracing::debug!("pipeline {name:?} built in {:.3} s", elapsed.as_secs_f64());
        if elapsed >= SAVE_AFTER_BUILD {
            if let Err(e) = self.save(device) {
                tracing::warn!("{e}");
            }
        }
    }

    pub(crate) fn stats(&self, device: &ash::Device) -> PipelineCacheStats {
        // SAFETY: the cache belongs to this device; reading its data needs
        // no external synchronisation.
        let driver_bytes = unsafe { device.get_pipeline_cache_data(self.handle) }
            .map(|d| d.len())
            .unwrap_or(0);
        PipelineCacheStats {
            file: self.file.clone(),
            loaded_bytes: self.loaded_bytes,
            pipelines_built: self.builds.load(Ordering::Relaxed),
            build_seconds: self.build_micros.load(Ordering::Relaxed) as f64 * 1e-6,
            pipelines_reused: 0,
            driver_bytes,
        }
    }

    /// Writes the driver's data to the file (atomically) when it changed.
    /// Returns the bytes written, `None` when nothing was written.
    pub(crate) fn save(&self, device: &ash::Device) -> Result<Option<usize>, GpuError> {
        let Some(path) = &self.file else {
            return Ok(None);
        };
        let mut saved = self.saved_crc.lock().unwrap_or_else(|e| e.into_inner());
        // SAFETY: as in stats.
        let data = unsafe { device.get_pipeline_cache_data(self.handle) }
            .map_err(vk_err("vkGetPipelineCacheData"))?;
        let crc = crc32fast::hash(&data);
        // Header-only data holds nothing worth keeping (and a driver whose
        // header does not match its device would only be rejected later).
        if *saved == Some(crc) || data.len() <= VULKAN_HEADER_BYTES || !self.key.matches(&data) {
            return Ok(None);
        }
        let merged = self.merged_with_file(device, path, &data)?;
        let written = merged.as_deref().unwrap_or(&data);
        write_atomically(path, &encode(written)).map_err(|source| GpuError::PipelineCacheSave {
            path: path.clone(),
            source,
        })?;
        // What this context contributed, so an unchanged cache is not
        // written again.
        *saved = Some(crc);
        tracing::debug!(
            "pipeline cache {}: {} bytes saved",
            path.display(),
            written.len()
        );
        Ok(Some(written.len()))
    }

    /// `ours` merged with what the file holds now, when another context
    /// (the viewer has two) or process wrote pipelines there since this one
    /// loaded it: the last writer then keeps everyone's. `None`: the file
    /// has nothing to add. The merge goes into a fresh cache seeded from
    /// the file, because a merge's destination must not be in use by other
    /// threads, and ours may be building pipelines right now.
    fn merged_with_file(
        &self,
        device: &ash::Device,
        path: &Path,
        ours: &[u8],
    ) -> Result<Option<Vec<u8>>, GpuError> {
        let Some(bytes) = read_file(path) else {
            return Ok(None);
        };
        let Ok(theirs) = decode(&bytes, &self.key) else {
            return Ok(None);
        };
        if theirs == ours || theirs.len() <= VULKAN_HEADER_BYTES {
            return Ok(None);
        }
        let info = vk::PipelineCacheCreateInfo::default().initial_data(theirs);
        // SAFETY: the data carries this driver's header (decode checked it);
        // `merged` is used by this function only and destroyed before it
        // returns; the source cache needs no external synchronisation.
        unsafe {
            let merged = device
                .create_pipeline_cache(&info, None)
                .map_err(vk_err("vkCreatePipelineCache"))?;
            let result = device
                .merge_pipeline_caches(merged, &[self.handle])
                .map_err(vk_err("vkMergePipelineCaches"))
                .and_then(|()| {
                    device
                        .get_pipeline_cache_data(merged)
                        .map_err(vk_err("vkGetPipelineCacheData"))
                });
            device.destroy_pipeline_cache(merged, None);
            result.map(Some)
        }
    }

    /// # Safety
    /// No pipeline creation may be using the cache (the context is dropping).
    pub(crate) unsafe fn destroy(&self, device: &ash::Device) {
        if let Err(e) = self.save(device) {
            tracing::warn!("{e}");
        }
        unsafe { device.destroy_pipeline_cache(self.handle, None) };
    }
}

/// The file's bytes, or `None` (logged) when missing, unreadable or too big.
fn read_file(path: &Path) -> Option<Vec<u8>> {
    let too_big = std::fs::metadata(path).ok()?.len() > MAX_FILE_BYTES;
    if too_big {
        tracing::info!("pipeline cache {} is over 512 MiB; ignored", path.display());
        return None;
    }
    std::fs::read(path)
        .inspect_err(|e| tracing::info!("pipeline cache {}: {e}", path.display()))
        .ok()
}

/// Temporary file in the same folder, then rename: readers see the old or
/// the new file, never a partial one.
fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let mut tmp = tempfile::NamedTempFile::new_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key() -> DriverKey {
        DriverKey {
            vendor_id: 0x10de,
            device_id: 0x2330,
            pipeline_cache_uuid: [7; 16],
        }
    }

    /// What a driver's vkGetPipelineCacheData returns: header, then blobs.
    fn driver_data(key: &DriverKey, payload: &[u8]) -> Vec<u8> {
        let mut d = Vec::new();
        d.extend_from_slice(&(VULKAN_HEADER_BYTES as u32).to_le_bytes());
        d.extend_from_slice(&1u32.to_le_bytes());
        d.extend_from_slice(&key.vendor_id.to_le_bytes());
        d.extend_from_slice(&key.device_id.to_le_bytes());
        d.extend_from_slice(&key.pipeline_cache_uuid);
        d.extend_from_slice(payload);
        d
    }

    #[test]
    fn round_trip_and_every_damage_is_refused() {
        let k = key();
        let data = driver_data(&k, b"compiled pipelines");
        let file = encode(&data);
        assert_eq!(decode(&file, &k), Ok(&data[..]));

        assert_eq!(
            decode(&file[..file.len() - 3], &k),
            Err(CacheFileError::Truncated {
                expected: data.len(),
                found: data.len() - 3
            })
        );
        let mut flipped = file.clone();
        *flipped.last_mut().unwrap() ^= 1;
        assert_eq!(decode(&flipped, &k), Err(CacheFileError::Checksum));
        assert_eq!(decode(b"VPPC", &k), Err(CacheFileError::NotACacheFile));
        assert_eq!(
            decode(&data, &k),
            Err(CacheFileError::NotACacheFile),
            "raw driver data without our wrapper"
        );

        let mut new_driver = k;
        new_driver.pipeline_cache_uuid[0] = 8;
        assert_eq!(decode(&file, &new_driver), Err(CacheFileError::OtherDriver));
        let mut other_device = k;
        other_device.device_id += 1;
        assert_eq!(
            decode(&file, &other_device),
            Err(CacheFileError::OtherDriver)
        );
        assert_ne!(k.file_name(), new_driver.file_name());
    }

    #[test]
    fn header_checks_length_and_version() {
        let k = key();
        let mut data = driver_data(&k, b"");
        assert!(k.matches(&data));
        data[4] = 2; // header version 2 is not one we know
        assert!(!k.matches(&data));
        let mut data = driver_data(&k, b"");
        data[0] = 200; // claims a header longer than the data
        assert!(!k.matches(&data));
        assert!(!k.matches(&data[..20]));
    }

    #[test]
    fn location_off_and_dir_override_the_environment() {
        assert_eq!(PipelineCacheLocation::Off.folder(), None);
        let dir = PathBuf::from("/tmp/x");
        assert_eq!(PipelineCacheLocation::Dir(dir.clone()).folder(), Some(dir));
    }

    #[test]
    fn atomic_write_replaces_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub").join("c.bin");
        write_atomically(&path, b"one").unwrap();
        write_atomically(&path, b"two!").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two!");
        let leftovers = std::fs::read_dir(path.parent().unwrap()).unwrap().count();
        assert_eq!(leftovers, 1, "no temporary files left behind");
    }
}
