//! Buffers and tensors on the device, with a size-classed pool so that one view
//! after another reuses the same allocations.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Weak};

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// Which kind of binding a pooled buffer serves.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BufferKind {
    Storage,
    Uniform,
}

#[derive(Default)]
pub(crate) struct PoolState {
    pub(crate) free: HashMap<(BufferKind, u64), Vec<(u64, wgpu::Buffer)>>,
    /// Bytes held by live buffers (in use, not in the free lists).
    pub live_bytes: u64,
    /// Highest `live_bytes` since the last reset.
    pub peak_bytes: u64,
    /// Bytes ever created (live + free).
    pub created_bytes: u64,
}

pub(crate) type Pool = Arc<Mutex<PoolState>>;

/// A device buffer that goes back to its pool when the last handle is dropped.
pub struct GpuBuffer {
    raw: Option<wgpu::Buffer>,
    /// Stable identity of the underlying allocation, used by the bind-group cache.
    pub id: u64,
    pub size: u64,
    pub kind: BufferKind,
    pool: Weak<Mutex<PoolState>>,
}

impl GpuBuffer {
    pub fn raw(&self) -> &wgpu::Buffer {
        self.raw.as_ref().expect("buffer already returned to its pool")
    }
}

impl Drop for GpuBuffer {
    fn drop(&mut self) {
        if let (Some(raw), Some(pool)) = (self.raw.take(), self.pool.upgrade()) {
            let mut p = pool.lock().unwrap();
            p.live_bytes = p.live_bytes.saturating_sub(self.size);
            p.free.entry((self.kind, self.size)).or_default().push((self.id, raw));
        }
    }
}

/// Rounds a request up to a size class: multiples of 256 bytes below 64 KiB,
/// then steps of 1/8 of the next power of two, so reuse is likely and waste < 12.5 %.
pub(crate) fn size_class(bytes: u64) -> u64 {
    let b = bytes.max(16);
    if b <= 65536 {
        return b.div_ceil(256) * 256;
    }
    let p = b.next_power_of_two();
    let step = p / 8;
    b.div_ceil(step) * step
}

pub(crate) fn take_or_create(device: &wgpu::Device, pool: &Pool, kind: BufferKind, bytes: u64) -> GpuBuffer {
    let size = size_class(bytes);
    let mut p = pool.lock().unwrap();
    let found = p.free.get_mut(&(kind, size)).and_then(|v| v.pop());
    let (id, raw) = match found {
        Some(x) => x,
        None => {
            let usage = match kind {
                BufferKind::Storage => wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
                BufferKind::Uniform => wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            };
            let raw = device.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                size,
                usage,
                mapped_at_creation: false,
            });
            p.created_bytes += size;
            (NEXT_ID.fetch_add(1, Ordering::Relaxed), raw)
        }
    };
    p.live_bytes += size;
    p.peak_bytes = p.peak_bytes.max(p.live_bytes);
    GpuBuffer {
        raw: Some(raw),
        id,
        size,
        kind,
        pool: Arc::downgrade(pool),
    }
}

/// A dense f32 tensor on the device. `offset` (in elements) lets several
/// tensors share one buffer, e.g. the halves of a channel concatenation.
#[derive(Clone)]
pub struct GpuTensor {
    pub buffer: Arc<GpuBuffer>,
    pub shape: Vec<usize>,
}

impl GpuTensor {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn bytes(&self) -> u64 {
        self.len() as u64 * 4
    }
    /// Dimension `i` counted from the end (0 = last).
    pub fn dim_from_end(&self, i: usize) -> usize {
        self.shape[self.shape.len() - 1 - i]
    }
}

/// One bound buffer range: `@binding(i)` gets the i-th entry.
#[derive(Clone)]
pub struct Binding {
    pub buffer: Arc<GpuBuffer>,
    pub offset: u64,
    /// `None` binds to the end of the buffer.
    pub size: Option<u64>,
}

impl From<&Arc<GpuBuffer>> for Binding {
    fn from(b: &Arc<GpuBuffer>) -> Self {
        Binding {
            buffer: b.clone(),
            offset: 0,
            size: None,
        }
    }
}
