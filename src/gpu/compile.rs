//! Pipeline compilation: one kernel spec to a compute pipeline, many of them
//! in parallel, the warm-up dispatch that makes lazily compiling drivers
//! (lavapipe compiles a pipeline at its first dispatch) compile up front, and
//! the counters that report compile time apart from run time.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use super::registry::{self, KernelSpec};
use crate::error::{Error, Result};

/// A compiled kernel: its pipeline and the explicit layout of group 0, built
/// from the shader's own declarations so that every binding exists even when a
/// kernel instance does not read it.
pub struct Kernel {
    /// The spec's key, for logs.
    pub label: String,
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    pub bindings: usize,
}

/// Environment variable that overrides the number of compile threads.
pub const THREADS_ENV: &str = "DDLMVS_COMPILE_THREADS";

/// Bytes of each placeholder buffer a warm-up dispatch binds (WebGPU's
/// default uniform binding limit, so one size fits uniform and storage slots).
const WARM_BUFFER_BYTES: u64 = 65536;

/// Pipelines compiled by a context and the wall time spent compiling them.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CompileStats {
    /// Distinct pipelines compiled (each key at most once per context).
    pub pipelines: usize,
    /// Wall seconds spent in `prepare` calls and in lazy compiles at submit.
    pub seconds: f64,
    /// Threads the last `prepare` that compiled anything used.
    pub threads: usize,
}

impl CompileStats {
    /// The change since an earlier reading (threads: the later one's).
    pub fn since(&self, earlier: &CompileStats) -> CompileStats {
        CompileStats {
            pipelines: self.pipelines - earlier.pipelines,
            seconds: self.seconds - earlier.seconds,
            threads: self.threads,
        }
    }
}

impl std::fmt::Display for CompileStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let t = if self.threads == 1 { "thread" } else { "threads" };
        write!(
            f,
            "compiled {} kernels in {:.1} s ({} {t})",
            self.pipelines, self.seconds, self.threads
        )
    }
}

/// Environment variable: when set, `prepare` prints the seconds of each of
/// its phases on stderr.
pub const LOG_ENV: &str = "DDLMVS_COMPILE_LOG";

/// Environment variable: `1` compiles on helper devices first when the
/// driver compiles at first dispatch (see [`warm_on_helpers`]). Off by
/// default: on the shared, saturated 2-core VM helpers made cold starts
/// slower (117 against 92 s for the demo); with free cores they were faster.
pub const HELPERS_ENV: &str = "DDLMVS_COMPILE_HELPERS";

/// Whether `DDLMVS_COMPILE_HELPERS` asks for helper devices.
pub fn helpers_wanted() -> bool {
    std::env::var(HELPERS_ENV).is_ok_and(|v| matches!(v.trim(), "1" | "on" | "true" | "yes"))
}

/// CPU seconds (user + system) this process used so far; 0 where
/// `/proc/self/stat` is unavailable. For the compile log only.
fn process_cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the command name (which ends with ')'): utime and stime are 14 and 15.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<f64> = rest.split_whitespace().filter_map(|x| x.parse().ok()).collect();
    // rest starts at field 3 (state, not numeric): numeric fields 4.. map to f[0..].
    if f.len() > 12 { (f[10] + f[11]) / 100.0 } else { 0.0 }
}

/// Wall and CPU seconds per phase of one `prepare`, printed when
/// `DDLMVS_COMPILE_LOG` is set (CPU / wall above 1 means parallel work).
pub struct PhaseLog {
    last: std::time::Instant,
    last_cpu: f64,
    phases: Vec<(&'static str, f64, f64)>,
}

impl PhaseLog {
    pub fn new() -> Self {
        PhaseLog {
            last: std::time::Instant::now(),
            last_cpu: process_cpu_seconds(),
            phases: Vec::new(),
        }
    }
    /// Ends the current phase under `name`.
    pub fn mark(&mut self, name: &'static str) {
        let now = std::time::Instant::now();
        let cpu = process_cpu_seconds();
        self.phases.push((name, (now - self.last).as_secs_f64(), cpu - self.last_cpu));
        self.last = now;
        self.last_cpu = cpu;
    }
    pub fn print(&self, pipelines: usize, threads: usize) {
        if std::env::var_os(LOG_ENV).is_some() {
            let parts: Vec<String> = self.phases.iter().map(|(n, s, c)| format!("{n} {s:.2} s (cpu {c:.2} s)")).collect();
            eprintln!("prepare: {pipelines} pipelines, {threads} threads: {}", parts.join(", "));
        }
    }
}

impl Default for PhaseLog {
    fn default() -> Self {
        Self::new()
    }
}

/// Compile threads: `DDLMVS_COMPILE_THREADS` when set to a positive integer,
/// else the number of cores.
pub fn compile_threads() -> usize {
    std::env::var(THREADS_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .filter(|n| *n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

/// Whether Mesa's on-disk shader cache is switched off by the environment.
pub fn mesa_cache_disabled() -> bool {
    ["MESA_SHADER_CACHE_DISABLE", "MESA_GLSL_CACHE_DISABLE"]
        .iter()
        .any(|k| std::env::var(k).is_ok_and(|v| matches!(v.trim(), "1" | "true" | "yes" | "TRUE")))
}

/// Applies `f` to every item on up to `threads` scoped threads; results come
/// back in item order whatever the scheduling.
pub fn parallel_map<T: Sync, R: Send>(items: &[T], threads: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.iter().map(&f).collect();
    }
    let next = AtomicUsize::new(0);
    let slots: Vec<Mutex<Option<R>>> = items.iter().map(|_| Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(item) = items.get(i) else { break };
                    let r = f(item);
                    *slots[i].lock().unwrap() = Some(r);
                }
            });
        }
    });
    slots
        .into_iter()
        .map(|m| m.into_inner().unwrap().expect("every item is processed"))
        .collect()
}

/// Environment variable: a folder where every assembled kernel is written as
/// `<key>.wgsl` when its pipeline is built, so a generated body can be read and diffed.
pub const DUMP_ENV: &str = "DDLMVS_DUMP_WGSL";

/// Writes `source` to `$DDLMVS_DUMP_WGSL/<key>.wgsl` when the variable is set
/// (a failure is one warning: dumping is a debugging aid, never an error).
fn dump_source(key: &str, source: &str) {
    let Some(dir) = std::env::var_os(DUMP_ENV).filter(|d| !d.is_empty()) else {
        return;
    };
    let dir = std::path::PathBuf::from(dir);
    let path = dir.join(format!("{}.wgsl", super::pipeline_cache::file_safe(key)));
    if let Err(e) = std::fs::create_dir_all(&dir).and_then(|_| std::fs::write(&path, source)) {
        eprintln!("warning: {DUMP_ENV}: cannot write {}: {e}", path.display());
    }
}

/// Validates a spec's WGSL with naga and creates its pipeline on `device`.
/// Device errors go to the device's error handler (the caller checks them).
pub fn build_kernel(device: &wgpu::Device, spec: &KernelSpec, cache: Option<&wgpu::PipelineCache>) -> Result<Kernel> {
    let t0 = std::time::Instant::now();
    let key = spec.key();
    let source = spec.source();
    dump_source(&key, &source);
    let module = registry::parse_and_validate(&source).map_err(|e| Error::Gpu(format!("kernel {key}: {e}")))?;
    let entries = registry::binding_layout(&module);
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some(spec.name),
        entries: &entries,
    });
    let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(spec.name),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    // Loop bounding and integer-division guards stop drivers from unrolling
    // and strength-reducing our fixed-trip loops; every kernel's loops have
    // constant bounds and divide by non-zero constants, so both are off.
    // Buffer bounds checks stay on.
    let checks = wgpu::ShaderRuntimeChecks {
        force_loop_bounding: false,
        int_div_checks: false,
        ..wgpu::ShaderRuntimeChecks::checked()
    };
    // SAFETY: see above; the kernels are validated by naga first.
    let shader = unsafe {
        device.create_shader_module_trusted(
            wgpu::ShaderModuleDescriptor {
                label: Some(spec.name),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            },
            checks,
        )
    };
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(spec.name),
        layout: Some(&pl),
        module: &shader,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache,
    });
    if std::env::var_os(LOG_ENV).is_some() && t0.elapsed().as_secs_f64() > 0.25 {
        eprintln!(
            "create pipeline {key}: {:.2} s ({} bytes of WGSL)",
            t0.elapsed().as_secs_f64(),
            spec.source().len()
        );
    }
    Ok(Kernel {
        label: key,
        pipeline,
        layout,
        bindings: entries.len(),
    })
}

/// Placeholder buffers, one per binding slot, for warm-up dispatches.
pub struct WarmBuffers {
    buffers: Vec<wgpu::Buffer>,
}

impl WarmBuffers {
    pub fn new(device: &wgpu::Device) -> Self {
        WarmBuffers { buffers: Vec::new() }.grown(device, 8)
    }

    fn grown(mut self, device: &wgpu::Device, n: usize) -> Self {
        while self.buffers.len() < n {
            self.buffers.push(device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("warm-up placeholder"),
                size: WARM_BUFFER_BYTES,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::UNIFORM,
                // wgpu zero-fills new buffers: parameter structs read as
                // zeros, so loops over run-time sizes do not iterate.
                mapped_at_creation: false,
            }));
        }
        self
    }

    /// Records one single-workgroup dispatch of each kernel (outputs land in
    /// the placeholders), submits and waits: a driver that compiles at first
    /// dispatch compiles them here.
    pub fn warm(mut self, device: &wgpu::Device, queue: &wgpu::Queue, kernels: &[&Kernel]) -> Result<Self> {
        let most = kernels.iter().map(|k| k.bindings).max().unwrap_or(0);
        self = self.grown(device, most);
        let groups: Vec<wgpu::BindGroup> = kernels
            .iter()
            .map(|k| {
                let entries: Vec<wgpu::BindGroupEntry> = (0..k.bindings)
                    .map(|i| wgpu::BindGroupEntry {
                        binding: i as u32,
                        resource: self.buffers[i].as_entire_binding(),
                    })
                    .collect();
                device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("warm-up"),
                    layout: &k.layout,
                    entries: &entries,
                })
            })
            .collect();
        // with the compile log on, one submission per kernel, each timed
        let each = std::env::var_os(LOG_ENV).is_some();
        let batches: Vec<&[&Kernel]> = if each { kernels.chunks(1).collect() } else { vec![kernels] };
        let mut at = 0;
        for batch in batches {
            let t0 = std::time::Instant::now();
            let mut enc = device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                for (k, bg) in batch.iter().zip(&groups[at..]) {
                    pass.set_pipeline(&k.pipeline);
                    pass.set_bind_group(0, bg, &[]);
                    pass.dispatch_workgroups(1, 1, 1);
                }
            }
            queue.submit([enc.finish()]);
            device
                .poll(wgpu::PollType::wait_indefinitely())
                .map_err(|e| Error::Gpu(format!("poll after warm-up: {e}")))?;
            if each && t0.elapsed().as_secs_f64() > 0.25 {
                eprintln!("warm-up of {}: {:.2} s", batch[0].label, t0.elapsed().as_secs_f64());
            }
            at += batch.len();
        }
        Ok(self)
    }
}

/// Compiles and warms `specs` on helper devices of `adapter`, one per thread,
/// so that a lazily compiling driver with an on-disk cache (lavapipe with
/// Mesa's shader cache) compiles them in parallel and the main device's own
/// warm-up then reads them from that cache. Errors here are not fatal: the
/// main device compiles whatever this missed.
pub fn warm_on_helpers(adapter: &wgpu::Adapter, specs: &[&KernelSpec], threads: usize) {
    let threads = threads.clamp(1, specs.len().max(1));
    let next = AtomicUsize::new(0);
    let info = adapter.get_info();
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                // A separate instance per helper: a driver may serialise work
                // per instance (llvmpipe shares one screen, and its locks, per instance).
                let Some(adapter) = same_adapter_new_instance(&info) else { return };
                // the kernels that share loads across a subgroup need the feature
                let features = adapter.features() & wgpu::Features::SUBGROUP;
                let Ok((device, queue)) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
                    label: Some("ddlmvs compile helper"),
                    required_features: features,
                    required_limits: wgpu::Limits::default(),
                    ..Default::default()
                })) else {
                    return;
                };
                device.on_uncaptured_error(std::sync::Arc::new(|_e: wgpu::Error| {}));
                let mut bufs = WarmBuffers::new(&device);
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(spec) = specs.get(i) else { break };
                    let Ok(k) = build_kernel(&device, spec, None) else { continue };
                    match bufs.warm(&device, &queue, &[&k]) {
                        Ok(b) => bufs = b,
                        Err(_) => return,
                    }
                }
            });
        }
    });
}

/// The adapter described by `info`, opened through a new wgpu instance.
fn same_adapter_new_instance(info: &wgpu::AdapterInfo) -> Option<wgpu::Adapter> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
    pollster::block_on(instance.enumerate_adapters(info.backend.into()))
        .into_iter()
        .find(|a| {
            let i = a.get_info();
            i.name == info.name && i.device == info.device && i.vendor == info.vendor && i.driver_info == info.driver_info
        })
}
