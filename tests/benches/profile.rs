//! Where the time goes (BENCHMARKS.md, "Kernels and profiles"): a
//! breakdown of one inference by stage, and the throughput of single
//! convolutions, raw matmuls and the fused GRU gates. Run one at a time
//! (they time the machine):
//!
//! `cargo bench --workspace --profile dev --bench profile -- stage|conv|matmul|conv_backward|weight_grad|lookup_backward|upsample_train`
//!
//! `stage` takes its size and iterations from `RAMDEPTH_PROFILE`
//! (`HxW,iterations`, default `384x512,8`) and times the paper's modules on
//! the operations the seam chooses (inference with oneDNN runs its
//! refinement channels-last instead, which `ramdepth bench` times). flex is
//! eager, but each timer still stops after reading a value back.
use std::time::Instant;

use burn::tensor::activation::{relu, tanh};
use burn::tensor::{DType, Device, Tensor};
use ramdepth_model::correlation::CorrelationVolume;
use ramdepth_model::geometry::{project, source_geometries};
use ramdepth_model::ops::{Activation, Ops, Path};
use ramdepth_model::RamDepthConfig;

use ramdepth_tests::random_views;

fn sync<const D: usize>(t: &Tensor<D>) {
    let _ = t.clone().slice_dim(0, 0..1).into_data();
}

fn timed<const D: usize>(acc: &mut f64, f: impl FnOnce() -> Tensor<D>) -> Tensor<D> {
    let start = Instant::now();
    let t = f();
    sync(&t);
    *acc += start.elapsed().as_secs_f64();
    t
}

fn settings() -> (usize, usize, usize) {
    let s = std::env::var("RAMDEPTH_PROFILE").unwrap_or_else(|_| "384x512,8".into());
    let (size, it) = s.split_once(',').unwrap_or((&s, "8"));
    let (h, w) = size.split_once('x').expect("HxW");
    (h.parse().unwrap(), w.parse().unwrap(), it.parse().unwrap())
}

fn stage_profile() {
    let (height, width, iterations) = settings();
    let device = Device::flex();
    let config = RamDepthConfig::paper();
    let model = config.init(&device);
    let views = random_views(4, height, width, &device);
    let _ = model.infer(&views, 1).depth().into_data();
    let n = views.num_sources();
    let mut t = [0f64; 9];
    let total = Instant::now();
    let [b, _, _, _] = views.reference.dims();
    let [_, _, c, hh, ww] = views.sources.dims();
    let all = Tensor::cat(vec![views.reference.clone(), views.sources.clone().reshape([b * n, c, hh, ww])], 0);
    let ops = Ops::choose(&device, DType::F32);
    let features = timed(&mut t[0], || model.feature_encoder.encode(all, &ops));
    let reference_output = timed(&mut t[1], || model.reference_encoder.encode(views.reference.clone(), &ops));
    let [_, f, h, w] = features.dims();
    let f0 = features.clone().slice_dim(0, 0..b);
    let geometry = source_geometries(&views.intrinsics, &views.poses, h, w);
    let volumes: Vec<CorrelationVolume> = (0..n)
        .map(|i| {
            let fi = features.clone().slice_dim(0, b * (i + 1)..b * (i + 2));
            let start = Instant::now();
            let v = CorrelationVolume::new(f0.clone(), fi.reshape([b, f, h, w]));
            sync(&v.volume);
            t[2] += start.elapsed().as_secs_f64();
            v
        })
        .collect();
    let hd = config.hidden_dim;
    let mut hidden = tanh(reference_output.clone().slice_dim(1, 0..hd));
    let context = relu(reference_output.clone().slice_dim(1, hd..reference_output.dims()[1]));
    let (offsets, update) = (model.offsets.as_ref().unwrap(), &model.update);
    let start = Instant::now();
    let offset_share = offsets.context_share(context.clone(), &ops);
    let update_share = update.context_share(context, &ops);
    t[3] += start.elapsed().as_secs_f64();
    let mut depth = Tensor::<4>::zeros([b, 1, h, w], &device);
    for s in 0..iterations {
        let i = s % n;
        let coords = timed(&mut t[4], || project(depth.clone(), &geometry[i]));
        let offsets = timed(&mut t[5], || offsets.forward(&offset_share, hidden.clone(), depth.clone(), &ops));
        let corr = timed(&mut t[6], || volumes[i].lookup(coords, Some(offsets), model.radius, &ops));
        let start = Instant::now();
        let (hnew, delta) = update.forward(hidden.clone(), &update_share, corr, depth.clone(), &ops);
        sync(&delta);
        t[7] += start.elapsed().as_secs_f64();
        hidden = hnew;
        depth = depth + delta;
    }
    let up = model.upsample.as_ref().unwrap();
    let _ = timed(&mut t[8], || up.forward(depth.clone(), hidden.clone(), &up.reference_response(reference_output.clone(), &ops), &ops));
    let total = total.elapsed().as_secs_f64();
    let names = [
        "feature encoder (5 views)",
        "reference encoder",
        "correlation volumes (4)",
        "the context's share (once)",
        "projection",
        "offset head",
        "lookup",
        "update (motion, ConvGRUs, depth head)",
        "convex upsampling (once)",
    ];
    println!("{height}x{width}, {iterations} iterations on {}: total {total:.3} s", ops.path().name());
    for (name, v) in names.iter().zip(t) {
        println!("| {name} | {v:.3} s | {:.1} % |", 100.0 * v / total);
    }
}

/// The convolutions that run once per iteration (and the upsampler's), by name.
fn update_convs(model: &ramdepth_model::RamDepth) -> Vec<(&'static str, &burn::nn::conv::Conv2d)> {
    let up = &model.update;
    let o = model.offsets.as_ref().unwrap();
    let u = model.upsample.as_ref().unwrap();
    vec![
        ("corr0 1x1 81→256", &up.corr0),
        ("corr1 3x3 256→192", &up.corr1),
        ("depth0 7x7 1→128", &up.depth0),
        ("depth1 3x3 128→64", &up.depth1),
        ("motion 3x3 256→127", &up.motion),
        ("gru convz 1x5 384→128", &up.gru_h.convz),
        ("gru convz 5x1 384→128", &up.gru_v.convz),
        ("head0 3x3 128→64", &up.head0),
        ("head1 3x3 64→1", &up.head1),
        ("offset 3x3 257→256", &o.conv.conv),
        ("offset out 1x1 256→162", &o.out),
        ("upsample 3x3 384→384", &u.conv0),
        ("upsample 1x1 384→576", &u.conv1),
    ]
}

/// Each convolution of the update at 1/8 of 384×512, alone.
fn conv_profile() {
    let device = Device::flex();
    let config = RamDepthConfig::paper();
    let model = config.init(&device);
    // The update's convolutions on the 1/8 grid of 384×512, one image; the
    // feature encoder's stride-1 convolutions at their resolutions, 5 views.
    let mut convs: Vec<_> = update_convs(&model).into_iter().map(|(name, c)| (name, c, 1, 48, 64)).collect();
    let stages = &model.feature_encoder.stages;
    convs.extend([
        ("encoder stage 0 3x3 64→64", &stages[0][0].conv1, 5, 192, 256),
        ("encoder stage 1 3x3 96→96", &stages[1][0].conv2, 5, 96, 128),
        ("encoder stage 2 3x3 128→128", &stages[2][0].conv2, 5, 48, 64),
    ]);
    let ops = Ops::choose(&device, DType::F32);
    println!("| convolution | burn | | `Ops::conv` | | max diff |");
    println!("|---|---|---|---|---|---|");
    for (name, conv, b, h, w) in convs {
        let [cout, cin, kh, kw] = conv.weight.val().dims();
        let x = Tensor::<4>::random([b, cin, h, w], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let _ = conv.forward(x.clone()).into_data();
        let reps = 10;
        let start = Instant::now();
        for _ in 0..reps {
            sync(&conv.forward(x.clone()));
        }
        let s = start.elapsed().as_secs_f64() / reps as f64;
        let start = Instant::now();
        for _ in 0..reps {
            sync(&ops.conv(conv, x.clone(), Activation::Identity));
        }
        let s2 = start.elapsed().as_secs_f64() / reps as f64;
        let diff = (conv.forward(x.clone()) - ops.conv(conv, x.clone(), Activation::Identity)).abs().max().into_scalar::<f32>();
        let flops = 2.0 * (b * cin * cout * kh * kw * h * w) as f64;
        println!("| {name} | {:.2} ms | {:.1} GFLOP/s | {:.2} ms | {:.1} GFLOP/s | {diff:.2e} |", 1e3 * s, flops / s / 1e9, 1e3 * s2, flops / s2 / 1e9);
    }
}

/// Raw matmul throughput of flex at a few shapes.
fn matmul_profile() {
    let device = Device::flex();
    for (m, k, n) in [(1024usize, 1024usize, 1024usize), (128, 1920, 3072), (256, 81, 3072), (256, 2304, 3072), (3072, 256, 3072)] {
        let a = Tensor::<2>::random([m, k], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let b = Tensor::<2>::random([k, n], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        sync(&a.clone().matmul(b.clone()));
        let reps = 10;
        let start = Instant::now();
        for _ in 0..reps {
            sync(&a.clone().matmul(b.clone()));
        }
        let s = start.elapsed().as_secs_f64() / reps as f64;
        println!("| matmul {m}x{k}x{n} | {:.2} ms | {:.1} GFLOP/s |", 1e3 * s, 2.0 * (m * n * k) as f64 / s / 1e9);
    }
}

/// Forward + backward of single convolutions under autodiff, the update's
/// at 1/8 of 256×320 and the feature encoder's stride-1 ones at their
/// resolutions (5 views): burn's conv against the seam's (`Ops::conv`).
fn conv_backward_profile() {
    let device = Device::flex().autodiff();
    let config = RamDepthConfig::paper();
    let model = config.init(&device);
    let mut convs: Vec<_> = update_convs(&model).into_iter().map(|(name, c)| (name, c, 1, 32, 40)).collect();
    let stages = &model.feature_encoder.stages;
    let encoder = &model.feature_encoder;
    convs.extend([
        ("encoder stem 7x7/2 3→64", &encoder.stem.conv, 5, 256, 320),
        ("encoder stage 0 3x3 64→64", &stages[0][0].conv1, 5, 128, 160),
        ("encoder stage 1 3x3/2 64→96", &stages[1][0].conv1, 5, 128, 160),
        ("encoder stage 1 1x1/2 64→96", &stages[1][0].downsample.as_ref().unwrap().conv, 5, 128, 160),
        ("encoder stage 1 3x3 96→96", &stages[1][0].conv2, 5, 64, 80),
        ("encoder stage 2 3x3/2 96→128", &stages[2][0].conv1, 5, 64, 80),
        ("encoder stage 2 3x3 128→128", &stages[2][0].conv2, 5, 32, 40),
    ]);
    for (name, conv, b, h, w) in convs {
        let [cout, cin, kh, kw] = conv.weight.val().dims();
        // The stem reads the images, which need no gradient.
        let x = Tensor::<4>::random([b, cin, h, w], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let x = if cin > 3 { x.require_grad() } else { x };
        let [_, _, ho, wo] = conv.forward(x.clone()).dims();
        let g = Tensor::<4>::random([b, cout, ho, wo], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let run = |f: &dyn Fn(Tensor<4>) -> Tensor<4>| {
            let grads = (f(x.clone()) * g.clone()).sum().backward();
            let gw = conv.weight.grad(&grads).unwrap();
            x.grad(&grads).unwrap_or_else(|| gw.reshape([1, 1, 1, cout * cin * kh * kw]))
        };
        let burn_conv = |x: Tensor<4>| conv.forward(x);
        let ops = Ops::choose(&device, DType::F32);
        let ours = |x: Tensor<4>| ops.conv(conv, x, Activation::Identity);
        let diff = (run(&burn_conv) - run(&ours)).abs().max().into_scalar::<f32>();
        let reps = 5;
        let start = Instant::now();
        for _ in 0..reps {
            let _ = run(&burn_conv).into_data();
        }
        let s = start.elapsed().as_secs_f64() / reps as f64;
        let start = Instant::now();
        for _ in 0..reps {
            let _ = run(&ours).into_data();
        }
        let s2 = start.elapsed().as_secs_f64() / reps as f64;
        let passes = if cin > 3 { 6.0 } else { 4.0 };
        let flops = passes * (b * cin * cout * kh * kw * ho * wo) as f64;
        println!(
            "| {name} | burn fwd+bwd {:.2} ms | {:.1} GFLOP/s | `Ops::conv` {:.2} ms | {:.1} GFLOP/s | dx diff {diff:.2e} |",
            1e3 * s,
            flops / s / 1e9,
            1e3 * s2,
            flops / s2 / 1e9
        );
    }
}

/// The weight gradient of each update convolution at 1/8 of 256×320, as
/// burn computes it (a convolution of the input, batch as channels, with the
/// output gradient as the kernel: `conv2d_weight_backward`) against one GEMM
/// of the output gradient with the input's im2col matrix.
fn weight_grad_profile() {
    use burn::tensor::module::conv2d;
    use burn::tensor::ops::ConvOptions;
    let device = Device::flex();
    let model = RamDepthConfig::paper().init(&device);
    let (h, w) = (32, 40);
    let normal = burn::tensor::Distribution::Normal(0.0, 1.0);
    for (name, conv) in update_convs(&model) {
        let [cout, cin, kh, kw] = conv.weight.val().dims();
        let (ph, pw) = (kh / 2, kw / 2);
        let x = Tensor::<4>::random([1, cin, h, w], normal, &device);
        let g = Tensor::<4>::random([1, cout, h, w], normal, &device);
        let by_conv = || {
            let options = ConvOptions::new([1, 1], [ph, pw], [1, 1], 1);
            conv2d(x.clone().swap_dims(0, 1), g.clone().swap_dims(0, 1), None, options).swap_dims(0, 1)
        };
        let by_gemm = || {
            // im2col [cin·kh·kw, h·w] from shifted slices of the padded input.
            let padded = x.clone().pad([(0, 0), (0, 0), (ph, ph), (pw, pw)], burn::tensor::ops::PadMode::Constant(0.0));
            let mut cols = Vec::with_capacity(kh * kw);
            for i in 0..kh {
                for j in 0..kw {
                    cols.push(padded.clone().slice([0..1, 0..cin, i..i + h, j..j + w]).reshape([cin, 1, h * w]));
                }
            }
            let cols = Tensor::cat(cols, 1).reshape([cin * kh * kw, h * w]);
            g.clone().reshape([cout, h * w]).matmul(cols.transpose()).reshape([cout, cin, kh, kw])
        };
        let diff = (by_conv() - by_gemm()).abs().max().into_scalar::<f32>();
        let reps = 5;
        let mut t = [0.0; 2];
        for _ in 0..reps {
            let start = Instant::now();
            sync(&by_conv());
            t[0] += start.elapsed().as_secs_f64() / reps as f64;
            let start = Instant::now();
            sync(&by_gemm());
            t[1] += start.elapsed().as_secs_f64() / reps as f64;
        }
        let flops = 2.0 * (cin * cout * kh * kw * h * w) as f64;
        println!(
            "| {name} | burn {:.2} ms ({:.1} GFLOP/s) | im2col GEMM {:.2} ms ({:.1} GFLOP/s) | max diff {diff:.2e} |",
            1e3 * t[0],
            flops / t[0] / 1e9,
            1e3 * t[1],
            flops / t[1] / 1e9
        );
    }
}

/// The training lookup (four gathers, their backward a scatter-add) at
/// 1/8 of 256×320, forward and backward into the volume, the coordinates'
/// offsets and (through the volume) nothing else: one iteration's lookup.
fn lookup_backward_profile() {
    let device = Device::flex().autodiff();
    let (h, w, r) = (32, 40, RamDepthConfig::paper().radius);
    let z = (2 * r + 1) * (2 * r + 1);
    let normal = burn::tensor::Distribution::Normal(0.0, 1.0);
    let f0 = Tensor::<4>::random([1, 64, h, w], normal, &device).require_grad();
    let f1 = Tensor::<4>::random([1, 64, h, w], normal, &device).require_grad();
    let coords = Tensor::<4>::random([1, h, w, 2], burn::tensor::Distribution::Uniform(0.0, 40.0), &device);
    let offsets = Tensor::<4>::random([1, 2 * z, h, w], normal, &device).require_grad();
    let mut t = [0.0f64; 3];
    let reps = 10;
    for _ in 0..reps {
        let start = Instant::now();
        let volume = CorrelationVolume::new(f0.clone(), f1.clone());
        sync(&volume.volume);
        t[0] += start.elapsed().as_secs_f64() / reps as f64;
        let start = Instant::now();
        let out = volume.lookup(coords.clone(), Some(offsets.clone()), r, &Ops::choose(&device, DType::F32));
        sync(&out);
        t[1] += start.elapsed().as_secs_f64() / reps as f64;
        let start = Instant::now();
        let grads = out.sum().backward();
        sync(&offsets.grad(&grads).unwrap());
        t[2] += start.elapsed().as_secs_f64() / reps as f64;
    }
    let mut alone = 0.0;
    for _ in 0..reps {
        let volume = CorrelationVolume::new(f0.clone(), f1.clone());
        sync(&volume.volume);
        let start = Instant::now();
        let grads = volume.volume.sum().backward();
        sync(&f0.grad(&grads).unwrap());
        alone += start.elapsed().as_secs_f64() / reps as f64;
    }
    println!(
        "| volume (forward) | {:.2} ms |\n| lookup forward | {:.2} ms |\n| backward (lookup and volume) | {:.2} ms |\n| the volume's backward alone | {:.2} ms |",
        1e3 * t[0],
        1e3 * t[1],
        1e3 * t[2],
        1e3 * alone
    );
}

/// The convex upsampler in a training step's iteration (32×40 grid,
/// forward and backward): all of it against its convolutions alone, the
/// rest being the softmax-weighted combination of the neighbours.
fn upsample_train_profile() {
    let device = Device::flex().autodiff();
    let model = RamDepthConfig::paper().init(&device);
    let up = model.upsample.as_ref().unwrap();
    let (h, w) = (32, 40);
    let random = |c: usize| Tensor::<4>::random([1, c, h, w], burn::tensor::Distribution::Normal(0.0, 1.0), &device).require_grad();
    let (hidden, reference, depth) = (random(128), random(256), random(1));
    // The reference's share (once per step in training) is recomputed in
    // both: a backward consumes its graph.
    let ops = Ops::choose(&device, DType::F32);
    let shared = || up.reference_response(reference.clone().detach(), &ops);
    let whole = || up.forward(depth.clone(), hidden.clone(), &shared(), &ops);
    let convs = || ops.conv(&up.conv1, ops.conv_split(&shared(), hidden.clone(), Activation::Relu), Activation::Identity).mul_scalar(0.25);
    let run = |f: &dyn Fn() -> Tensor<4>| {
        let start = Instant::now();
        let y = f();
        let grads = (y.clone() * y).sum().backward();
        let _ = hidden.grad(&grads).unwrap().into_data();
        start.elapsed().as_secs_f64()
    };
    let mask = Tensor::<4>::random([1, 576, h, w], burn::tensor::Distribution::Normal(0.0, 1.0), &device).require_grad();
    let alone = |composed: bool| {
        let start = Instant::now();
        let path = if composed { Path::Burn } else { Path::Flex };
        let composition = |mask: Tensor<4>, depth| ramdepth_model::upsample::convex_combination_composed(mask.mul_scalar(0.25), depth);
        let y = Ops::new(&device, DType::F32, path).unwrap().convex_combination(mask.clone(), depth.clone(), 0.25, composition);
        let grads = (y.clone() * y).sum().backward();
        let _ = mask.grad(&grads).unwrap().into_data();
        start.elapsed().as_secs_f64()
    };
    let reps = 10;
    let mut t = [0.0; 4];
    for _ in 0..reps {
        t[0] += run(&whole);
        t[1] += run(&convs);
        t[2] += alone(false);
        t[3] += alone(true);
    }
    let ms = |v: f64| 1e3 * v / reps as f64;
    println!(
        "upsampler per training iteration (32x40, forward + backward, mean of {reps}): all {:.2} ms, its convolutions {:.2} ms; the combination alone {:.2} ms (burn's operations: {:.2} ms)",
        ms(t[0]), ms(t[1]), ms(t[2]), ms(t[3])
    );
}

fn main() {
    let which = std::env::args().skip(1).find(|a| !a.starts_with('-')).unwrap_or_else(|| "stage".into());
    match which.as_str() {
        "stage" => stage_profile(),
        "conv" => conv_profile(),
        "matmul" => matmul_profile(),
        "conv_backward" => conv_backward_profile(),
        "weight_grad" => weight_grad_profile(),
        "lookup_backward" => lookup_backward_profile(),
        "upsample_train" => upsample_train_profile(),
        other => eprintln!("unknown profile `{other}`: expected stage, conv, matmul, conv_backward, weight_grad, lookup_backward or upsample_train"),
    }
}
