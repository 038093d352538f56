//! The device context: adapter selection, pipeline and bind-group caches,
//! uploads, downloads and submission.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use super::buffer::Binding;
use super::buffer::{BufferKind, GpuBuffer, GpuTensor, Pool, PoolState, take_or_create};
use super::command::{CommandList, Dispatch};
use super::compile::{
    CompileStats, PhaseLog, WarmBuffers, build_kernel, helpers_wanted, mesa_cache_disabled, parallel_map, warm_on_helpers,
};
use super::compile::{Kernel, compile_threads};
use super::pipeline_cache::{DiskCache, default_cache_dir};
use super::registry::KernelSpec;
use crate::error::{Error, Result};

type BindKey = (String, Vec<(u64, u64, u64)>);

/// A wgpu device plus everything the engine caches on it. Cheap to share via `Arc`.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    /// Human-readable adapter description (name, backend, driver).
    pub adapter_name: String,
    pipelines: Mutex<HashMap<String, Arc<Kernel>>>,
    bind_groups: Mutex<HashMap<BindKey, wgpu::BindGroup>>,
    pool: Pool,
    errors: Arc<Mutex<Vec<String>>>,
    /// The largest buffer asked for beyond the device's binding limit since the last check
    /// (`needed`, `limit` in bytes); reported by [`Gpu::check_errors`] before anything else.
    over_limit: Mutex<Option<(u64, u64)>>,
    dummy: Mutex<Option<Arc<GpuBuffer>>>,
    /// The adapter, when this context opened the device (for helper devices).
    adapter: Option<wgpu::Adapter>,
    /// The driver compiles pipelines at their first dispatch (CPU adapters).
    lazy_compile: bool,
    disk_cache: OnceLock<DiskCache>,
    stats: Mutex<CompileStats>,
    /// Kernels may use subgroup operations (see [`Gpu::subgroups`]).
    subgroups: bool,
}

/// The first few keys of a compile batch, for error messages.
fn key_list(specs: &[(String, &KernelSpec)]) -> String {
    let shown: Vec<&str> = specs.iter().take(3).map(|(k, _)| k.as_str()).collect();
    let more = specs.len().saturating_sub(shown.len());
    if more > 0 {
        format!("{} and {more} more kernels", shown.join(", "))
    } else {
        shown.join(", ")
    }
}

/// Environment variable: `0` or `off` disables the pipeline-cache file.
pub const PIPELINE_CACHE_ENV: &str = "DDLMVS_PIPELINE_CACHE";

fn disk_cache_wanted() -> bool {
    !std::env::var(PIPELINE_CACHE_ENV).is_ok_and(|v| matches!(v.trim(), "0" | "off" | "false" | "no"))
}

impl Drop for Gpu {
    fn drop(&mut self) {
        if let Some(c) = self.disk_cache.get() {
            c.save();
        }
    }
}

const BIND_GROUP_CACHE_LIMIT: usize = 8192;

/// Environment variable: `0` or `off` keeps kernels off subgroup operations.
pub const SUBGROUPS_ENV: &str = "DDLMVS_SUBGROUPS";

fn subgroups_usable(device: &wgpu::Device, adapter: Option<&wgpu::Adapter>) -> bool {
    let off = std::env::var(SUBGROUPS_ENV).is_ok_and(|v| matches!(v.trim(), "0" | "off" | "false" | "no"));
    !off && device.features().contains(wgpu::Features::SUBGROUP) && adapter.is_some_and(|a| a.get_info().subgroup_min_size >= 8)
}

impl Gpu {
    /// Opens the best available adapter with WebGPU's default limits.
    pub fn new() -> Result<Arc<Gpu>> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            ..Default::default()
        }))
        .map_err(|e| {
            Error::Gpu(format!(
                "no GPU adapter found ({e}); install a Vulkan driver, e.g. `apt-get install mesa-vulkan-drivers` for the CPU driver lavapipe"
            ))
        })?;
        let info = adapter.get_info();
        let cache_dir = default_cache_dir().filter(|_| disk_cache_wanted());
        let mut features = adapter.features() & wgpu::Features::SUBGROUP;
        if cache_dir.is_some() {
            features |= adapter.features() & wgpu::Features::PIPELINE_CACHE;
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("ddlmvs"),
            required_features: features,
            required_limits: wgpu::Limits::default(),
            ..Default::default()
        }))
        .map_err(|e| Error::Gpu(format!("adapter {} refused a device: {e}", info.name)))?;
        Ok(Self::from_adapter_device(device, queue, &adapter, cache_dir.as_deref()))
    }

    /// Builds the context on a device and queue the host application already owns
    /// (e.g. a renderer). The engine needs only WebGPU's default limits. No
    /// pipeline-cache file is used and pipelines are not warmed up by a dispatch
    /// (see [`Gpu::from_adapter_device`] for both).
    pub fn from_device(device: wgpu::Device, queue: wgpu::Queue, adapter_name: String) -> Arc<Gpu> {
        Self::build(device, queue, adapter_name, None, false)
    }

    /// Like [`Gpu::from_device`], knowing the adapter the device came from:
    /// drivers that compile at first dispatch (CPU adapters such as lavapipe)
    /// get their pipelines warmed up in `prepare`, and with `cache_dir` (and a
    /// device created with `Features::PIPELINE_CACHE`) pipelines go through a
    /// cache file per adapter in that folder (see [`default_cache_dir`]).
    pub fn from_adapter_device(device: wgpu::Device, queue: wgpu::Queue, adapter: &wgpu::Adapter, cache_dir: Option<&Path>) -> Arc<Gpu> {
        let info = adapter.get_info();
        let name = format!("{} ({:?}, {} {})", info.name, info.backend, info.driver, info.driver_info);
        let lazy = info.device_type == wgpu::DeviceType::Cpu;
        let gpu = Self::build(device, queue, name, Some(adapter.clone()), lazy);
        if let Some(dir) = cache_dir
            && let Some(c) = DiskCache::open(&gpu.device, &info, dir)
        {
            let _ = gpu.disk_cache.set(c);
        }
        gpu
    }

    fn build(
        device: wgpu::Device,
        queue: wgpu::Queue,
        adapter_name: String,
        adapter: Option<wgpu::Adapter>,
        lazy_compile: bool,
    ) -> Arc<Gpu> {
        let errors: Arc<Mutex<Vec<String>>> = Arc::default();
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock().unwrap().push(e.to_string());
        }));
        let subgroups = subgroups_usable(&device, adapter.as_ref());
        Arc::new(Gpu {
            subgroups,
            device,
            queue,
            adapter_name,
            pipelines: Mutex::default(),
            bind_groups: Mutex::default(),
            pool: Arc::new(Mutex::new(PoolState::default())),
            errors,
            over_limit: Mutex::default(),
            dummy: Mutex::default(),
            adapter,
            lazy_compile,
            disk_cache: OnceLock::new(),
            stats: Mutex::default(),
        })
    }

    /// Whether kernels may use subgroup operations: the device was created
    /// with `Features::SUBGROUP` and the adapter's subgroups hold at least 8
    /// invocations (the convolutions share weights across 8 lanes). Unknown,
    /// hence false, on a host-owned device without its adapter
    /// ([`Gpu::from_device`]). `DDLMVS_SUBGROUPS=0` turns them off.
    pub fn subgroups(&self) -> bool {
        self.subgroups
    }

    /// Fails with the first device error recorded since the last check.
    pub fn check_errors(&self) -> Result<()> {
        let mut errs = self.errors.lock().unwrap();
        if let Some((needed, limit)) = self.over_limit.lock().unwrap().take() {
            // what follows from a buffer that could not be made is not worth reporting
            errs.clear();
            return Err(Error::DeviceLimit { needed, limit });
        }
        if errs.is_empty() {
            Ok(())
        } else {
            let msg = errs.join("; ");
            errs.clear();
            Err(Error::Gpu(msg))
        }
    }

    // ---- memory ---------------------------------------------------------

    /// The most bytes one storage buffer may hold here: the smaller of the device's buffer
    /// and storage-binding limits.
    pub fn max_binding_bytes(&self) -> u64 {
        let l = self.device.limits();
        l.max_buffer_size.min(l.max_storage_buffer_binding_size)
    }

    /// The device memory a view may hold when the caller sets no budget: sixteen of the
    /// largest buffers the device allows (2 GiB at WebGPU's default 128 MiB binding limit).
    /// wgpu reports no memory size, so this follows the adapter's limits.
    pub fn default_memory_budget(&self) -> u64 {
        16 * self.max_binding_bytes()
    }

    /// A storage buffer of `bytes`. Beyond [`Gpu::max_binding_bytes`] a 16-byte stand-in is
    /// returned and the next [`Gpu::check_errors`] fails with [`Error::DeviceLimit`].
    pub fn buffer(&self, bytes: u64) -> Arc<GpuBuffer> {
        let limit = self.max_binding_bytes();
        if bytes > limit {
            let mut o = self.over_limit.lock().unwrap();
            if o.is_none_or(|(n, _)| bytes > n) {
                *o = Some((bytes, limit));
            }
            return Arc::new(take_or_create(&self.device, &self.pool, BufferKind::Storage, 16));
        }
        Arc::new(take_or_create(&self.device, &self.pool, BufferKind::Storage, bytes))
    }

    /// A small storage buffer to bind where a kernel instance reads nothing.
    pub fn dummy_storage(&self) -> Arc<GpuBuffer> {
        self.dummy.lock().unwrap().get_or_insert_with(|| self.buffer(16)).clone()
    }

    /// A tensor with unspecified contents.
    pub fn tensor(&self, shape: &[usize]) -> GpuTensor {
        let n: usize = shape.iter().product();
        GpuTensor {
            buffer: self.buffer(n as u64 * 4),
            shape: shape.to_vec(),
        }
    }

    pub fn upload(&self, shape: &[usize], data: &[f32]) -> GpuTensor {
        assert_eq!(shape.iter().product::<usize>(), data.len());
        let t = self.tensor(shape);
        self.queue.write_buffer(t.buffer.raw(), 0, bytemuck::cast_slice(data));
        t
    }

    /// A storage buffer holding `data` (read-only data such as weights).
    pub fn storage(&self, data: &[u8]) -> Arc<GpuBuffer> {
        let b = self.buffer(data.len().div_ceil(16) as u64 * 16);
        self.write_padded(&b, data);
        b
    }

    /// A uniform buffer holding `data` (padded to 16 bytes).
    /// The uniform block of `spec`'s run-time values, or `None` for a template
    /// without any. Bind it after the template's own bindings.
    pub fn dims_uniform(&self, spec: &KernelSpec) -> Option<Binding> {
        let words = spec.has_runtime_values().then(|| spec.dims_words())?;
        Some((&self.uniform(bytemuck::cast_slice(&words))).into())
    }

    pub fn uniform(&self, data: &[u8]) -> Arc<GpuBuffer> {
        let b = take_or_create(&self.device, &self.pool, BufferKind::Uniform, data.len() as u64);
        self.write_padded(&b, data);
        Arc::new(b)
    }

    /// Writes `data` at the start of `b`, zero-padded to a multiple of 16 bytes.
    fn write_padded(&self, b: &GpuBuffer, data: &[u8]) {
        let mut padded = data.to_vec();
        padded.resize(data.len().div_ceil(16) * 16, 0);
        self.queue.write_buffer(b.raw(), 0, &padded);
    }

    pub fn write(&self, t: &GpuTensor, data: &[f32]) {
        assert_eq!(t.len(), data.len());
        self.queue.write_buffer(t.buffer.raw(), 0, bytemuck::cast_slice(data));
    }

    /// Copies a tensor back to the host (waits for all submitted work).
    pub fn read(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        self.read_range(&t.buffer, 0, t.len())
    }

    pub fn read_range(&self, buf: &GpuBuffer, offset_elems: usize, len: usize) -> Result<Vec<f32>> {
        let bytes = (len as u64 * 4).max(4);
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes.div_ceil(4) * 4,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(buf.raw(), offset_elems as u64 * 4, &staging, 0, len as u64 * 4);
        self.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("poll: {e}")))?;
        rx.recv()
            .map_err(|_| Error::Gpu("readback callback never ran".into()))?
            .map_err(|e| Error::Gpu(format!("readback: {e}")))?;
        let view = staging.slice(..).get_mapped_range().map_err(|e| Error::Gpu(format!("map: {e}")))?;
        let out: Vec<f32> = bytemuck::cast_slice(&view[..len * 4]).to_vec();
        drop(view);
        staging.unmap();
        self.check_errors()?;
        Ok(out)
    }

    /// Bytes currently held by live engine buffers.
    pub fn live_bytes(&self) -> u64 {
        self.pool.lock().unwrap().live_bytes
    }
    /// Highest live byte count since `reset_peak`.
    pub fn peak_bytes(&self) -> u64 {
        self.pool.lock().unwrap().peak_bytes
    }
    pub fn reset_peak(&self) {
        let mut p = self.pool.lock().unwrap();
        p.peak_bytes = p.live_bytes;
    }
    /// Bytes ever allocated from the device (pooled buffers included), less those
    /// [`Gpu::release_pooled`] gave back.
    pub fn created_bytes(&self) -> u64 {
        self.pool.lock().unwrap().created_bytes
    }

    /// Destroys the pool's free buffers (kept for reuse), so that the device holds only
    /// live ones; returns the bytes given back.
    pub fn release_pooled(&self) -> u64 {
        let mut p = self.pool.lock().unwrap();
        let freed: u64 = p.free.drain().flat_map(|(_, v)| v).map(|(_, b)| b.size()).sum();
        p.created_bytes = p.created_bytes.saturating_sub(freed);
        freed
    }

    // ---- kernels --------------------------------------------------------

    /// The compiled pipeline of `spec`, compiling it now (on this thread) if
    /// no `prepare` call did; counted in [`Gpu::compile_stats`].
    pub fn pipeline(&self, spec: &KernelSpec) -> Result<Arc<Kernel>> {
        let key = spec.key();
        if let Some(p) = self.pipelines.lock().unwrap().get(&key) {
            return Ok(p.clone());
        }
        let t = Instant::now();
        let k = Arc::new(build_kernel(&self.device, spec, self.cache())?);
        self.check_errors().map_err(|e| match e {
            Error::DeviceLimit { .. } => e,
            e => Error::Gpu(format!("kernel {key}: {e}")),
        })?;
        self.pipelines.lock().unwrap().insert(key, k.clone());
        let mut st = self.stats.lock().unwrap();
        st.pipelines += 1;
        st.seconds += t.elapsed().as_secs_f64();
        st.threads = st.threads.max(1);
        if let Some(c) = self.disk_cache.get() {
            c.mark_dirty();
        }
        Ok(k)
    }

    fn cache(&self) -> Option<&wgpu::PipelineCache> {
        self.disk_cache.get().map(|c| &c.cache)
    }

    fn bind_group(&self, d: &Dispatch, kernel: &Kernel) -> Result<wgpu::BindGroup> {
        if d.bindings.len() != kernel.bindings {
            return Err(Error::Gpu(format!(
                "{}: kernel {} declares {} bindings, {} given",
                d.label,
                d.kernel.name,
                kernel.bindings,
                d.bindings.len()
            )));
        }
        let key: BindKey = (
            d.kernel.key(),
            d.bindings
                .iter()
                .map(|b| (b.buffer.id, b.offset, b.size.unwrap_or(u64::MAX)))
                .collect(),
        );
        let mut cache = self.bind_groups.lock().unwrap();
        if let Some(bg) = cache.get(&key) {
            return Ok(bg.clone());
        }
        let entries: Vec<wgpu::BindGroupEntry> = d
            .bindings
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: b.buffer.raw(),
                    offset: b.offset,
                    size: b.size.and_then(wgpu::BufferSize::new),
                }),
            })
            .collect();
        let bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(d.label),
            layout: &kernel.layout,
            entries: &entries,
        });
        if cache.len() > BIND_GROUP_CACHE_LIMIT {
            cache.clear();
        }
        cache.insert(key, bg.clone());
        Ok(bg)
    }

    /// Compiles (once) every pipeline a list needs, in parallel, so that
    /// submitting it compiles nothing; returns what this call compiled.
    pub fn prepare(&self, list: &CommandList) -> Result<CompileStats> {
        let specs: Vec<&KernelSpec> = list.dispatches.iter().map(|d| &d.kernel).collect();
        self.prepare_refs(&specs, compile_threads())
    }

    /// [`Gpu::prepare`] for a list of specs (duplicates and specs compiled
    /// before are skipped), on [`compile_threads`] threads.
    pub fn prepare_specs(&self, specs: &[KernelSpec]) -> Result<CompileStats> {
        self.prepare_specs_threads(specs, compile_threads())
    }

    /// [`Gpu::prepare_specs`] on at most `threads` threads (at least one).
    pub fn prepare_specs_threads(&self, specs: &[KernelSpec], threads: usize) -> Result<CompileStats> {
        let refs: Vec<&KernelSpec> = specs.iter().collect();
        self.prepare_refs(&refs, threads)
    }

    /// As [`Gpu::prepare_specs`], with the driver's compiles spread over helper
    /// devices on every compile thread whatever `DDLMVS_COMPILE_HELPERS` says:
    /// for filling Mesa's shader cache up front (`ddlmvs precompile`).
    pub fn prepare_specs_on_helpers(&self, specs: &[KernelSpec]) -> Result<CompileStats> {
        let refs: Vec<&KernelSpec> = specs.iter().collect();
        self.prepare_refs_with(&refs, compile_threads(), true)
    }

    fn prepare_refs(&self, specs: &[&KernelSpec], threads: usize) -> Result<CompileStats> {
        self.prepare_refs_with(specs, threads, helpers_wanted())
    }

    fn prepare_refs_with(&self, specs: &[&KernelSpec], threads: usize, helpers: bool) -> Result<CompileStats> {
        let t = Instant::now();
        let missing = self.missing(specs);
        if missing.is_empty() {
            return Ok(CompileStats::default());
        }
        let threads = threads.clamp(1, missing.len());
        let mut phases = PhaseLog::new();
        // The driver may compile at first dispatch (lavapipe): with a disk
        // cache behind it, helper devices can fill the cache in parallel
        // first (opt-in, see `compile::HELPERS_ENV`).
        if self.lazy_compile
            && threads > 1
            && helpers
            && !mesa_cache_disabled()
            && let Some(adapter) = &self.adapter
        {
            let specs: Vec<&KernelSpec> = missing.iter().map(|(_, s)| *s).collect();
            warm_on_helpers(adapter, &specs, threads);
            phases.mark("helper devices");
        }
        let built = parallel_map(&missing, threads, |(_, spec)| build_kernel(&self.device, spec, self.cache()));
        self.check_errors().map_err(|e| match e {
            Error::DeviceLimit { .. } => e,
            e => Error::Gpu(format!("compiling {}: {e}", key_list(&missing))),
        })?;
        let kernels: Vec<Arc<Kernel>> = built.into_iter().map(|k| k.map(Arc::new)).collect::<Result<_>>()?;
        phases.mark("create pipelines");
        if self.lazy_compile {
            let refs: Vec<&Kernel> = kernels.iter().map(|k| k.as_ref()).collect();
            WarmBuffers::new(&self.device).warm(&self.device, &self.queue, &refs)?;
            self.check_errors()?;
            phases.mark("warm-up dispatch");
        }
        phases.print(kernels.len(), threads);
        {
            let mut map = self.pipelines.lock().unwrap();
            for ((key, _), k) in missing.into_iter().zip(kernels.iter()) {
                map.insert(key, k.clone());
            }
        }
        if let Some(c) = self.disk_cache.get() {
            c.mark_dirty();
            c.save();
        }
        let done = CompileStats {
            pipelines: kernels.len(),
            seconds: t.elapsed().as_secs_f64(),
            threads,
        };
        let mut st = self.stats.lock().unwrap();
        st.pipelines += done.pipelines;
        st.seconds += done.seconds;
        st.threads = threads;
        Ok(done)
    }

    /// The distinct specs (by key, first occurrence first) not compiled yet.
    fn missing<'a>(&self, specs: &[&'a KernelSpec]) -> Vec<(String, &'a KernelSpec)> {
        let map = self.pipelines.lock().unwrap();
        let mut seen = std::collections::HashSet::new();
        specs
            .iter()
            .map(|s| (s.key(), *s))
            .filter(|(k, _)| !map.contains_key(k) && seen.insert(k.clone()))
            .collect()
    }

    /// Pipelines compiled by this context so far and the time it took.
    pub fn compile_stats(&self) -> CompileStats {
        *self.stats.lock().unwrap()
    }

    /// The pipeline-cache file this context reads and writes, if any.
    pub fn pipeline_cache_path(&self) -> Option<&Path> {
        self.disk_cache.get().map(|c| c.path.as_path())
    }

    /// Encodes and submits a command list; does not wait.
    pub fn submit(&self, list: &CommandList) -> Result<()> {
        let mut resolved = Vec::with_capacity(list.dispatches.len());
        for d in &list.dispatches {
            let k = self.pipeline(&d.kernel)?;
            let bg = self.bind_group(d, &k)?;
            resolved.push((k, bg, d.groups));
        }
        let mut enc = self.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: None,
                timestamp_writes: None,
            });
            for (k, bg, g) in &resolved {
                pass.set_pipeline(&k.pipeline);
                pass.set_bind_group(0, bg, &[]);
                pass.dispatch_workgroups(g[0], g[1], g[2]);
            }
        }
        self.queue.submit([enc.finish()]);
        self.check_errors()
    }

    /// Blocks until all submitted work is done.
    pub fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("poll: {e}")))?;
        self.check_errors()
    }

    /// Runs a list in runs of equal labels, waiting after each, and returns
    /// (label, seconds, multiply-accumulates) per label, summed. For benchmarks.
    pub fn run_timed(&self, list: &CommandList) -> Result<Vec<(&'static str, f64, u64)>> {
        self.prepare(list)?;
        self.wait()?;
        let mut out: Vec<(&'static str, f64, u64)> = Vec::new();
        let mut i = 0;
        while i < list.dispatches.len() {
            let label = list.dispatches[i].label;
            let mut j = i;
            while j < list.dispatches.len() && list.dispatches[j].label == label {
                j += 1;
            }
            let part = CommandList {
                dispatches: list.dispatches[i..j].to_vec(),
            };
            let t = std::time::Instant::now();
            self.run(&part)?;
            let dt = t.elapsed().as_secs_f64();
            match out.iter_mut().find(|e| e.0 == label) {
                Some(e) => {
                    e.1 += dt;
                    e.2 += part.total_macs();
                }
                None => out.push((label, dt, part.total_macs())),
            }
            i = j;
        }
        Ok(out)
    }

    /// Submits and waits.
    pub fn run(&self, list: &CommandList) -> Result<()> {
        self.submit(list)?;
        self.wait()
    }
}

/// Recording a kernel whose template reads run-time shape values: their
/// uniform block is made on the device, so these live beside [`Gpu`] and
/// `command.rs` stays plain data.
impl CommandList {
    /// Records a kernel whose template may read run-time shape values: their
    /// uniform block ([`Gpu::dims_uniform`]) is bound after `bindings`.
    pub fn push_shaped(
        &mut self,
        gpu: &Gpu,
        label: &'static str,
        kernel: KernelSpec,
        mut bindings: Vec<Binding>,
        invocations: usize,
        macs: u64,
    ) {
        bindings.extend(gpu.dims_uniform(&kernel));
        self.push(label, kernel, bindings, invocations, macs);
    }
    /// [`Self::push_shaped`] labelled with the kernel's own name (its [`super::Shader`]'s
    /// file stem), for callers whose stage name is the kernel's.
    pub fn push_kernel(&mut self, gpu: &Gpu, kernel: KernelSpec, bindings: Vec<Binding>, invocations: usize, macs: u64) {
        let label = kernel.name;
        self.push_shaped(gpu, label, kernel, bindings, invocations, macs);
    }
}
