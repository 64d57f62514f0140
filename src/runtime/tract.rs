//! tract as the runtime: the graph is loaded once, plans are optimised and cached per
//! concrete input shape (image sizes and keypoint counts), and matmuls run multithreaded.

use std::cell::Cell;
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use tract_onnx::pb;
use tract_onnx::prelude::*;

use super::{Input, NodeTime, Output};
use crate::error::{Error, Result};

type Plan = Arc<TypedRunnableModel>;

/// Plans kept at once; each holds its packed weights, so the cache is bounded.
pub const MAX_PLANS: usize = 4;

/// The loaded graph: typed once with symbolic dims, or, where tract can type a graph only
/// with concrete shapes (the `alike` backbone's size-dependent Pad), kept untyped and typed
/// per input shape.
enum Loaded {
    Typed(TypedModel),
    PerShape(InferenceModel),
}

pub struct TractEngine {
    loaded: Loaded,
    /// The graph's input names in its order: inputs are bound by name, like onnxruntime does.
    input_names: Vec<String>,
    /// Output names, and whether each is declared i64 (tract may hand back another integer
    /// type, e.g. TDim, for values it derived from shapes).
    outputs: Vec<(String, bool)>,
    /// Where this graph's plans run.
    threads: Threads,
    /// Whether plans get the faer kernels (`super::kernels`).
    kernels: bool,
    plans: Mutex<HashMap<Vec<usize>, Plan>>,
}

fn tract_err(context: &str) -> impl Fn(TractError) -> Error + '_ {
    move |e| Error::runtime(context, "tract").caused_by(e)
}

impl TractEngine {
    /// Loads `proto`; its plans run on `threads` threads, with our kernels when `kernels`.
    pub fn new(proto: &pb::ModelProto, origin: &str, threads: usize, kernels: bool) -> Result<Self> {
        // A damaged file can still panic inside tract's loader (an upstream bug, not a
        // property of the file): that becomes this file's error, not a crash.
        let load = || -> Result<Loaded> {
            let inference = tract_onnx::onnx().model_for_proto_model(proto).map_err(tract_err(origin))?;
            Ok(match inference.clone().into_typed().and_then(|m| m.into_decluttered()) {
                Ok(typed) => Loaded::Typed(typed),
                Err(_) => Loaded::PerShape(inference),
            })
        };
        let loaded = std::panic::catch_unwind(std::panic::AssertUnwindSafe(load))
            .map_err(|_| Error::graph(origin, "tract failed on this graph while loading it (a damaged file?)"))??;
        let input_names = proto.graph.iter().flat_map(|g| &g.input).map(|i| i.name.clone()).collect();
        let outputs = proto
            .graph
            .iter()
            .flat_map(|g| &g.output)
            .map(|o| {
                let is_i64 = matches!(
                    o.r#type.as_ref().and_then(|t| t.value.as_ref()),
                    Some(pb::type_proto::Value::TensorType(t)) if t.elem_type == pb::tensor_proto::DataType::Int64 as i32
                );
                (o.name.clone(), is_i64)
            })
            .collect();
        Ok(Self {
            loaded,
            input_names,
            outputs,
            threads: match threads {
                0 | 1 => Threads::Caller,
                threads => Threads::Pool(shared_pool(threads)?),
            },
            kernels,
            plans: Mutex::new(HashMap::new()),
        })
    }

    /// The plan for the shapes of these inputs, optimised once per shape: every symbolic dim
    /// (image sizes, keypoint counts) is made concrete, because tract picks its matmul kernels
    /// and packing by cost only for concrete sizes, and a symbolic plan falls back to generic
    /// ones (much slower, as `man bench` shows).
    fn plan(&self, inputs: &[Input]) -> Result<Plan> {
        let key: Vec<usize> = inputs.iter().flat_map(|i| i.shape.iter().copied()).collect();
        if let Some(plan) = self.plans.lock().expect("plan cache").get(&key) {
            return Ok(plan.clone());
        }
        let concrete = match &self.loaded {
            Loaded::Typed(typed) => {
                let mut subs = HashMap::new();
                for (index, input) in inputs.iter().enumerate() {
                    let fact = typed.input_fact(index).map_err(tract_err("reading an input's shape"))?;
                    for (dim, &value) in fact.shape.iter().zip(&input.shape) {
                        if let TDim::Sym(symbol) = dim {
                            subs.insert(symbol.clone(), TDim::Val(value as i64));
                        }
                    }
                }
                typed.set_symbols(&subs)
            }
            Loaded::PerShape(inference) => {
                let mut model = inference.clone();
                for (index, input) in inputs.iter().enumerate() {
                    let fact = InferenceFact::dt_shape(f32::datum_type(), &input.shape);
                    model = model.with_input_fact(index, fact).map_err(tract_err("setting an input's shape"))?;
                }
                model
                    .into_typed()
                    .and_then(|mut m| {
                        if self.kernels {
                            super::kernels::rewrite_before_declutter(&mut m)?;
                        }
                        Ok(m)
                    })
                    .and_then(|m| m.into_decluttered())
            }
        };
        let executor = match &self.threads {
            Threads::Caller => tract_linalg::multithread::Executor::SingleThread,
            Threads::Pool(pool) => tract_linalg::multithread::Executor::MultiThread(pool.threads.clone()),
        };
        let options = RunOptions { executor: Some(executor), ..Default::default() };
        let plan = concrete
            .and_then(|mut m| {
                if self.kernels {
                    super::kernels::rewrite(&mut m)?;
                }
                m.into_optimized()
            })
            .and_then(|m| m.into_runnable_with_options(&options))
            .map_err(tract_err("optimising the graph"))?;
        let mut plans = self.plans.lock().expect("plan cache");
        if plans.len() >= MAX_PLANS {
            // Shapes rarely repeat once the cache is full (e.g. an evaluation over many pairs).
            plans.clear();
        }
        plans.insert(key, plan.clone());
        Ok(plan)
    }
}

impl TractEngine {
    /// The inputs in the graph's order, each found by its name.
    fn bind(&self, mut inputs: Vec<Input>) -> Result<Vec<Input>> {
        let bound = self
            .input_names
            .iter()
            .map(|name| {
                let at = inputs.iter().position(|i| i.name == name);
                at.map(|at| inputs.swap_remove(at))
                    .ok_or_else(|| Error::runtime("tract", format!("no value for the graph input `{name}`")))
            })
            .collect::<Result<Vec<_>>>()?;
        match inputs.first() {
            Some(extra) => Err(Error::runtime("tract", format!("the graph has no input `{}`", extra.name))),
            None => Ok(bound),
        }
    }
}

impl TractEngine {
    pub fn run(&self, inputs: Vec<Input>) -> Result<BTreeMap<String, Output>> {
        let inputs = self.bind(inputs)?;
        let plan = self.plan(&inputs)?;
        let values = input_values(inputs)?;
        let outputs = self.threads.run(|| plan.run(values)).map_err(tract_err("running the graph"))?;
        self.outputs.iter().zip(outputs).map(|((name, is_i64), t)| Ok((name.clone(), output(&t, *is_i64)?))).collect()
    }

    /// Runs the graph twice and times every node of the second run. The first pays for the
    /// plan and for the first touch of every buffer (the dense maps' tens of megabytes of
    /// page faults), which the timed runs of `man bench` reuse; a profile of it put those
    /// costs on whichever ops allocate.
    pub fn profile(&self, inputs: Vec<Input>) -> Result<Vec<NodeTime>> {
        let inputs = self.bind(inputs)?;
        let plan = self.plan(&inputs)?;
        let values = input_values(inputs)?;
        self.threads.run(|| plan.run(values.clone())).map_err(tract_err("running the graph"))?;
        let mut state = plan.spawn().map_err(tract_err("starting a run"))?;
        let mut times = Vec::new();
        self.threads
            .run(|| {
                state.run_plan_with_eval(values, |context, op_state, node, inputs| {
                    let start = Instant::now();
                    let outputs = tract_onnx::tract_core::plan::eval(context, op_state, node, inputs);
                    times.push(NodeTime {
                        op: node.op().name().to_string(),
                        node: node.name.clone(),
                        ms: start.elapsed().as_secs_f64() * 1e3,
                    });
                    outputs
                })
            })
            .map_err(tract_err("running the graph"))?;
        Ok(times)
    }
}

/// Runs `run` on this pool thread while the pool's other threads look for its ops' tasks
/// instead of going to sleep between ops: waking a sleeping thread is slow next to an op's
/// tasks: a [512 × 256] · [256 × 256] product's tasks would often all run on the plan's
/// thread, and the GNN's products would leave the other thread idle.
fn awake<R: Send>(run: impl FnOnce() -> R + Send) -> R {
    let done = AtomicBool::new(false);
    // A thread that is already busy returns at once: the plan's own thread, waiting inside
    // one of the plan's ops, would otherwise look on top of it until the plan ended, never.
    let look = || {
        if !BUSY.get() {
            let _busy = Busy::now();
            while !done.load(Ordering::Acquire) {
                if rayon::yield_now() != Some(rayon::Yield::Executed) {
                    std::hint::spin_loop();
                }
            }
        }
    };
    rayon::scope(|scope| {
        for _ in 1..rayon::current_num_threads() {
            scope.spawn(|_| look());
        }
        let (_busy, _done) = (Busy::now(), Done(&done));
        run()
    })
}

thread_local! {
    /// Whether this thread runs a plan or looks for one's tasks, further down its stack.
    static BUSY: Cell<bool> = const { Cell::new(false) };
}

/// This thread busy while it lives, and as before once dropped (unwinding too).
struct Busy(bool);

impl Busy {
    fn now() -> Self {
        Busy(BUSY.replace(true))
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        BUSY.set(self.0);
    }
}

/// Ends the looking when dropped: when the plan has run, or has panicked.
struct Done<'a>(&'a AtomicBool);

impl Drop for Done<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// Where a graph's plans run: on the calling thread (a graph of one thread, so that callers on
/// several threads, as `man extract`'s jobs, run their plans side by side), or on a pool of
/// threads shared with the process's other graphs of its size.
enum Threads {
    Caller,
    Pool(Arc<SharedPool>),
}

impl Threads {
    /// Runs a plan's `run`, its ops' tasks spread over the pool.
    fn run<R: Send>(&self, run: impl FnOnce() -> R + Send) -> R {
        match self {
            Threads::Caller => run(),
            Threads::Pool(pool) => pool.run(|| awake(run)),
        }
    }
}

/// A pool of threads with the turn its plans take: one plan at a time. A pool thread that
/// waits inside one plan's op runs whatever job the pool has, another caller's whole plan
/// included, and tract's matmul holds a thread-local scratch space for the whole op: with
/// plans run from several threads at once, the second plan's matmul on that thread would find
/// it borrowed and panic (inside rayon, an abort).
struct SharedPool {
    threads: Arc<rayon::ThreadPool>,
    turn: Mutex<()>,
}

impl SharedPool {
    /// Runs `run` inside the pool once no other plan runs there.
    fn run<R: Send>(&self, run: impl FnOnce() -> R + Send) -> R {
        // The turn guards no data: a plan that panicked leaves nothing to repair.
        let _turn = self.turn.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        self.threads.install(run)
    }
}

/// The process's pool of `threads` threads, built on first use. A plan runs inside it, not
/// beside it: each multithreaded op then starts on the thread already running the plan,
/// instead of handing its work to sleeping pool threads and waiting for them (a hand-off that
/// costs as much as a small product, per op). One pool for every graph, so that a process's
/// graphs do not keep pools of their own on the same cores.
fn shared_pool(threads: usize) -> Result<Arc<SharedPool>> {
    static POOLS: Mutex<BTreeMap<usize, Arc<SharedPool>>> = Mutex::new(BTreeMap::new());
    let mut pools = POOLS.lock().expect("thread pools");
    if let Some(pool) = pools.get(&threads) {
        return Ok(pool.clone());
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("man-tract-{i}"))
        .num_threads(threads)
        .build()
        .map_err(|e| Error::runtime("tract", format!("starting {threads} threads: {e}")))?;
    let shared = SharedPool { threads: Arc::new(pool), turn: Mutex::new(()) };
    Ok(pools.entry(threads).or_insert(Arc::new(shared)).clone())
}

fn input_values(inputs: Vec<Input>) -> Result<TVec<TValue>> {
    inputs
        .into_iter()
        .map(|i| Tensor::from_shape(&i.shape, &i.data).map(|t| t.into_tvalue()))
        .collect::<TractResult<TVec<_>>>()
        .map_err(tract_err("building an input tensor"))
}

fn output(t: &Tensor, is_i64: bool) -> Result<Output> {
    let shape = t.shape().to_vec();
    Ok(if is_i64 { Output::I64(shape, values(t)?) } else { Output::F32(shape, values(t)?) })
}

/// A tensor's values as `T`, in order, its memory copied at once: ndarray's iteration over a
/// view of dynamic rank, value by value, took about as long on ALIKE-n's dense map as the
/// backbone's own ops.
fn values<T: Datum + Copy>(t: &Tensor) -> Result<Vec<T>> {
    let read = tract_err("reading an output");
    let cast = t.cast_to::<T>().map_err(&read)?;
    Ok(cast.try_as_plain_ram().map_err(&read)?.as_slice::<T>().map_err(&read)?.to_vec())
}
