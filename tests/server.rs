//! Integration tests of the forecast service: the real server on an ephemeral port, called over HTTP.

use std::time::Duration;

use base64::Engine;
use candle_core::Device;
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};
use surgwam::model::{ModelConfig, WorldModel};
use surgwam::server::{self, RunningServer, ServeSettings};

fn args() -> ServeSettings {
    ServeSettings {
        weights: "weights".into(),
        encoder_weights: None,
        precision: Default::default(),
        host: "127.0.0.1".into(),
        port: 0,
        max_batch_size: 4,
        max_batch_wait_ms: 5,
        queue_capacity: 32,
        request_timeout_s: 60.0,
        max_body_bytes: 4 * 1024 * 1024,
        step_cache: 64,
        api_key: None,
        max_frame_pixels: surgwam::server::input::DEFAULT_MAX_FRAME_PIXELS,
        max_output_pixels: surgwam::server::input::DEFAULT_MAX_OUTPUT_PIXELS,
        shutdown_timeout_s: 30.0,
        max_live_sessions: 8,
        live_idle_timeout_s: 30.0,
        max_connections: 1024,
        header_read_timeout_s: 10.0,
    }
}

async fn start(args: ServeSettings) -> (RunningServer, String) {
    let (model, _) = WorldModel::random(&ModelConfig::tiny(), &Device::Cpu).unwrap();
    start_model(args, model).await
}

async fn start_model(args: ServeSettings, model: WorldModel) -> (RunningServer, String) {
    let s = server::start(&args, model, false).await.unwrap();
    let url = format!("http://{}", s.addr);
    (s, url)
}

/// A 160 x 90 frame with a gradient and a bright disc at (cx, cy), PNG or JPEG.
fn frame(cx: f32, cy: f32, jpeg: bool, w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        let d = ((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)).sqrt();
        let spot = if d < 8.0 { 120 } else { 0 };
        image::Rgb([(100 + x / 2 + spot) as u8, (40 + y + spot / 2) as u8, (60 + spot) as u8])
    });
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(
        &mut buf,
        if jpeg {
            image::ImageFormat::Jpeg
        } else {
            image::ImageFormat::Png
        },
    )
    .unwrap();
    buf.into_inner()
}

fn points() -> Vec<[f32; 2]> {
    (0..5).map(|t| [40.0 + 6.0 * t as f32, 30.0 + 3.0 * t as f32]).collect()
}

fn frames_b64() -> Vec<String> {
    points()
        .iter()
        .map(|p| base64::engine::general_purpose::STANDARD.encode(frame(p[0], p[1], false, 160, 90)))
        .collect()
}

fn body() -> Value {
    json!({"frames": frames_b64(), "points": points()})
}

async fn post_json(client: &reqwest::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = client.post(format!("{url}/forecast")).json(body).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

fn multipart_form(frames: Vec<Vec<u8>>, points: &str) -> Form {
    let mut form = Form::new();
    for (i, f) in frames.into_iter().enumerate() {
        form = form.part(
            "frame",
            Part::bytes(f)
                .file_name(format!("{i}.png"))
                .mime_str("image/png")
                .unwrap(),
        );
    }
    form.text("points", points.to_string())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_forecast_returns_trajectory_frames_and_timings() {
    let (s, url) = start(args()).await;
    let client = reqwest::Client::new();
    let r = client
        .post(format!("{url}/forecast"))
        .json(&body())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    for h in [
        "x-encode-time-ms",
        "x-rollout-time-ms",
        "x-decode-time-ms",
        "x-total-time-ms",
        "x-batch-size",
    ] {
        assert!(r.headers().contains_key(h), "missing header {h}");
    }
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["mode"], "chunked");
    assert_eq!(v["horizon"], 15);
    assert_eq!(v["model"]["preset"], "tiny");
    assert_eq!(v["model"]["trained"], false);
    assert_eq!(v["input_size"], json!({"width": 160, "height": 90}));
    let traj = v["trajectory"].as_array().unwrap();
    assert_eq!(traj.len(), 15);
    for (j, p) in traj.iter().enumerate() {
        assert_eq!(p["step"], j + 1);
        let (x, xn) = (p["x"].as_f64().unwrap(), p["x_norm"].as_f64().unwrap());
        let (y, yn) = (p["y"].as_f64().unwrap(), p["y_norm"].as_f64().unwrap());
        assert!((x - xn * 160.0).abs() < 1e-3 && (y - yn * 90.0).abs() < 1e-3);
    }
    let frames = v["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 15);
    let png = base64::engine::general_purpose::STANDARD
        .decode(frames[14]["png_base64"].as_str().unwrap())
        .unwrap();
    let img = image::load_from_memory(&png).unwrap();
    assert_eq!((img.width(), img.height()), (128, 128));
    for stage in ["queue", "encode", "rollout", "decode", "total"] {
        assert!(v["timings_ms"][stage].as_f64().unwrap() >= 0.0);
    }
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn multipart_forecast_with_options_and_jpeg_frames() {
    let (s, url) = start(args()).await;
    let client = reqwest::Client::new();
    let frames = points().iter().map(|p| frame(p[0], p[1], true, 160, 90)).collect();
    let form = multipart_form(frames, &serde_json::to_string(&points()).unwrap())
        .text("mode", "oneshot")
        .text("horizon", "6")
        .text("output_size", "input");
    let r = client
        .post(format!("{url}/forecast"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["mode"], "oneshot");
    assert_eq!(v["trajectory"].as_array().unwrap().len(), 6);
    let frames = v["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 6);
    assert_eq!(
        (frames[0]["width"].as_u64(), frames[0]["height"].as_u64()),
        (Some(160), Some(90))
    );

    let form = multipart_form(
        points().iter().map(|p| frame(p[0], p[1], false, 160, 90)).collect(),
        &serde_json::to_string(&points()).unwrap(),
    )
    .text("return_frames", "false");
    let v: Value = client
        .post(format!("{url}/forecast"))
        .multipart(form)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(v.get("frames").is_none(), "frames must be absent when not asked for");
    assert_eq!(v["trajectory"].as_array().unwrap().len(), 15);
    s.stop().await.unwrap();
}

async fn expect_error(r: reqwest::Response, status: u16, error_type: &str, case: &str) {
    let got = r.status().as_u16();
    let text = r.text().await.unwrap();
    assert_eq!(got, status, "{case}: status {got}, body {text}");
    let v: Value = serde_json::from_str(&text).unwrap_or_else(|_| panic!("{case}: body is not JSON: {text}"));
    assert_eq!(v["error_type"], error_type, "{case}: {text}");
    assert!(v["error"].as_str().is_some_and(|e| !e.is_empty()), "{case}: {text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_input_gets_a_clear_4xx_and_the_server_keeps_serving() {
    let mut a = args();
    a.max_body_bytes = 256 * 1024;
    let (s, url) = start(a).await;
    let c = reqwest::Client::new();
    let post = || c.post(format!("{url}/forecast"));
    let with = |f: &dyn Fn(&mut Value)| {
        let mut b = body();
        f(&mut b);
        b
    };
    let b64 = |bytes: &[u8]| base64::engine::general_purpose::STANDARD.encode(bytes);
    let good_png = frame(10.0, 10.0, false, 160, 90);

    let json_cases: Vec<(&str, Value, &str)> = vec![
        (
            "four frames",
            with(&|b| {
                b["frames"].as_array_mut().unwrap().pop();
            }),
            "expected 5 frames",
        ),
        (
            "six points",
            with(&|b| b["points"].as_array_mut().unwrap().push(json!([1, 1]))),
            "expected 5 points",
        ),
        (
            "corrupt png",
            with(&|b| b["frames"][2] = json!(b64(b"\x89PNG\r\n\x1a\nnot really"))),
            "frame 2: PNG is cut short inside its header",
        ),
        (
            "truncated png",
            with(&|b| b["frames"][1] = json!(b64(&good_png[..good_png.len() / 2]))),
            "frame 1: PNG is cut short",
        ),
        (
            "not base64",
            with(&|b| b["frames"][0] = json!("@@@@")),
            "not valid base64",
        ),
        (
            "sizes differ",
            with(&|b| b["frames"][3] = json!(b64(&frame(5.0, 5.0, false, 100, 90)))),
            "differ in size",
        ),
        (
            "out of image",
            with(&|b| b["points"][4] = json!([161.0, 20.0])),
            "outside the 160x90 frame",
        ),
        ("negative", with(&|b| b["points"][0] = json!([-1.0, 20.0])), "outside"),
        (
            "huge number, echoed short",
            with(&|b| b["points"][0] = json!([1e308, 20.0])),
            "[1e308, 20] lies outside",
        ),
        (
            "infinite",
            json!({"frames": frames_b64(), "points": "[[1e999, 1]]"}),
            "points must be",
        ),
        ("point not a pair", with(&|b| b["points"][1] = json!([1.0])), "pairs"),
        (
            "point not a number",
            with(&|b| b["points"][1] = json!(["a", 2])),
            "not a number",
        ),
        (
            "missing points",
            json!({"frames": frames_b64()}),
            "missing field `points`",
        ),
        ("missing frames", json!({"points": points()}), "missing field `frames`"),
        (
            "unknown field",
            with(&|b| b["colour"] = json!("blue")),
            "unknown field `colour`",
        ),
        ("bad mode", with(&|b| b["mode"] = json!("teleport")), "unknown mode"),
        (
            "horizon not multiple",
            with(&|b| b["horizon"] = json!(4)),
            "horizon must be a multiple of 3",
        ),
        (
            "horizon too long",
            with(&|b| b["horizon"] = json!(18)),
            "horizon must be",
        ),
        ("horizon zero", with(&|b| b["horizon"] = json!(0)), "horizon must be"),
        ("horizon fraction", with(&|b| b["horizon"] = json!(4.5)), "whole number"),
    ];
    for (case, b, needle) in json_cases {
        let r = post().json(&b).send().await.unwrap();
        let status = r.status().as_u16();
        let v: Value = r.json().await.unwrap();
        assert_eq!(status, 422, "{case}: {v}");
        assert_eq!(v["error_type"], "validation", "{case}: {v}");
        assert!(v["error"].as_str().unwrap().contains(needle), "{case}: {v}");
    }
    // NaN is not JSON; in the multipart points field it is named as such.
    let nan = multipart_form(
        (0..5).map(|_| good_png.clone()).collect(),
        "[[NaN,1],[1,1],[1,1],[1,1],[1,1]]",
    );
    let r = post().multipart(nan).send().await.unwrap();
    let v: Value = r.json().await.unwrap();
    assert!(v["error"].as_str().unwrap().contains("finite"), "{v}");
    let unknown = multipart_form(
        (0..5).map(|_| good_png.clone()).collect(),
        "[[1,1],[1,1],[1,1],[1,1],[1,1]]",
    )
    .text("zoom", "2");
    expect_error(
        post().multipart(unknown).send().await.unwrap(),
        422,
        "validation",
        "unknown multipart field",
    )
    .await;
    let no_points = Form::new().part("frame", Part::bytes(good_png.clone()));
    expect_error(
        post().multipart(no_points).send().await.unwrap(),
        422,
        "validation",
        "multipart without points",
    )
    .await;

    // The server answers an oversize body before reading all of it; a client still writing may then
    // see the connection closed instead of the answer (broken pipe), so an attempt may be repeated.
    async fn answered(send: impl Fn() -> reqwest::RequestBuilder) -> reqwest::Response {
        for _ in 0..4 {
            if let Ok(r) = send().send().await {
                return r;
            }
        }
        panic!("no answer to an oversize request in 4 attempts");
    }
    expect_error(
        answered(|| {
            post()
                .body(vec![b'x'; 300 * 1024])
                .header("content-type", "application/json")
        })
        .await,
        413,
        "payload_too_large",
        "oversize json",
    )
    .await;
    expect_error(
        answered(|| post().multipart(multipart_form((0..5).map(|_| vec![7u8; 80 * 1024]).collect(), "[]"))).await,
        413,
        "payload_too_large",
        "oversize multipart",
    )
    .await;
    expect_error(
        post()
            .body("hello")
            .header("content-type", "text/plain")
            .send()
            .await
            .unwrap(),
        415,
        "unsupported_media_type",
        "text/plain",
    )
    .await;
    // A media type that only starts like JSON is not JSON.
    expect_error(
        post()
            .body(serde_json::to_vec(&body()).unwrap())
            .header("content-type", "application/json-patch+json")
            .send()
            .await
            .unwrap(),
        415,
        "unsupported_media_type",
        "application/json-patch+json",
    )
    .await;
    // JSON with a charset parameter is still JSON.
    let r = post()
        .body(serde_json::to_vec(&body()).unwrap())
        .header("content-type", "application/json; charset=utf-8")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "json with charset");
    // A repeated option field is refused, not last-wins.
    let twice = multipart_form(
        (0..5).map(|_| good_png.clone()).collect(),
        &serde_json::to_string(&points()).unwrap(),
    )
    .text("mode", "chunked")
    .text("mode", "oneshot");
    expect_error(
        post().multipart(twice).send().await.unwrap(),
        422,
        "validation",
        "repeated mode",
    )
    .await;
    expect_error(
        post()
            .body("")
            .header("content-type", "application/json")
            .send()
            .await
            .unwrap(),
        400,
        "empty",
        "empty json",
    )
    .await;
    expect_error(post().send().await.unwrap(), 400, "empty", "no body at all").await;
    expect_error(
        post()
            .body("{\"frames\": [")
            .header("content-type", "application/json")
            .send()
            .await
            .unwrap(),
        422,
        "validation",
        "truncated json",
    )
    .await;
    let truncated = "--XYZ\r\nContent-Disposition: form-data; name=\"frame\"; filename=\"a.png\"\r\nContent-Type: image/png\r\n\r\n\u{89}PNG partial";
    expect_error(
        post()
            .body(truncated)
            .header("content-type", "multipart/form-data; boundary=XYZ")
            .send()
            .await
            .unwrap(),
        400,
        "bad_request",
        "truncated multipart",
    )
    .await;
    expect_error(
        post()
            .body("")
            .header("content-type", "multipart/form-data; boundary=XYZ")
            .send()
            .await
            .unwrap(),
        400,
        "bad_request",
        "empty multipart",
    )
    .await;
    expect_error(
        post()
            .body("x")
            .header("content-type", "multipart/form-data")
            .send()
            .await
            .unwrap(),
        400,
        "bad_request",
        "multipart without boundary",
    )
    .await;
    expect_error(
        c.get(format!("{url}/forecast")).send().await.unwrap(),
        405,
        "method_not_allowed",
        "GET /forecast",
    )
    .await;
    expect_error(
        c.get(format!("{url}/nowhere")).send().await.unwrap(),
        404,
        "not_found",
        "unknown route",
    )
    .await;

    // Still alive and still right.
    assert_eq!(c.get(format!("{url}/health")).send().await.unwrap().status(), 200);
    let (status, v) = post_json(&c, &url, &body()).await;
    assert_eq!(status, 200, "{v}");
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn thirty_two_parallel_requests_get_200_or_429_and_none_hangs() {
    let mut a = args();
    a.queue_capacity = 4;
    a.max_batch_size = 2;
    let (s, url) = start(a).await;
    let c = reqwest::Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .unwrap();
    let b = json!({"frames": frames_b64(), "points": points(), "return_frames": false});
    let tasks: Vec<_> = (0..32)
        .map(|_| {
            let (c, url, b) = (c.clone(), url.clone(), b.clone());
            tokio::spawn(async move {
                let r = c.post(format!("{url}/forecast")).json(&b).send().await.unwrap();
                let retry = r.headers().get("retry-after").is_some();
                (r.status().as_u16(), retry)
            })
        })
        .collect();
    let mut counts = (0, 0);
    for t in tasks {
        let (status, retry) = tokio::time::timeout(Duration::from_secs(150), t)
            .await
            .expect("a request hung")
            .unwrap();
        match status {
            200 => counts.0 += 1,
            429 => {
                assert!(retry, "429 without Retry-After");
                counts.1 += 1
            }
            other => panic!("unexpected status {other}"),
        }
    }
    println!("32 parallel requests: {} x 200, {} x 429", counts.0, counts.1);
    assert!(counts.0 >= 1, "no request was served");
    assert_eq!(counts.0 + counts.1, 32);
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batched_results_equal_the_same_requests_run_one_by_one() {
    let mut a = args();
    a.max_batch_size = 4;
    a.max_batch_wait_ms = 300;
    a.step_cache = 0; // the batched run must encode its own history, not reuse the lone runs'
    let (s, url) = start(a).await;
    let c = reqwest::Client::new();
    let bodies: Vec<Value> = (0..4)
        .map(|i| {
            let pts: Vec<[f32; 2]> = points()
                .iter()
                .map(|p| [p[0] + 9.0 * i as f32, p[1] + 4.0 * i as f32])
                .collect();
            let frames: Vec<String> = pts
                .iter()
                .map(|p| base64::engine::general_purpose::STANDARD.encode(frame(p[0], p[1], false, 160, 90)))
                .collect();
            json!({"frames": frames, "points": pts, "horizon": ([15, 9, 15, 3])[i]})
        })
        .collect();
    let mut alone = Vec::new();
    for b in &bodies {
        let (status, v) = post_json(&c, &url, b).await;
        assert_eq!(status, 200);
        assert_eq!(v["batch_size"], 1);
        alone.push(v);
    }
    let tasks: Vec<_> = bodies
        .iter()
        .cloned()
        .map(|b| {
            let (c, url) = (c.clone(), url.clone());
            tokio::spawn(async move { post_json(&c, &url, &b).await })
        })
        .collect();
    let mut max_batch = 0;
    for (i, t) in tasks.into_iter().enumerate() {
        let (status, v) = t.await.unwrap();
        assert_eq!(status, 200);
        max_batch = max_batch.max(v["batch_size"].as_u64().unwrap());
        let (ta, tb) = (
            alone[i]["trajectory"].as_array().unwrap(),
            v["trajectory"].as_array().unwrap(),
        );
        assert_eq!(ta.len(), tb.len());
        for (pa, pb) in ta.iter().zip(tb) {
            assert!((pa["x_norm"].as_f64().unwrap() - pb["x_norm"].as_f64().unwrap()).abs() < 1e-4);
            assert!((pa["y_norm"].as_f64().unwrap() - pb["y_norm"].as_f64().unwrap()).abs() < 1e-4);
        }
        let decode = |v: &Value, j: usize| {
            let png = base64::engine::general_purpose::STANDARD
                .decode(v["frames"][j]["png_base64"].as_str().unwrap())
                .unwrap();
            image::load_from_memory(&png).unwrap().to_rgb8().into_raw()
        };
        for j in 0..ta.len() {
            let (fa, fb) = (decode(&alone[i], j), decode(&v, j));
            let worst = fa
                .iter()
                .zip(&fb)
                .map(|(a, b)| (*a as i32 - *b as i32).abs())
                .max()
                .unwrap();
            assert!(worst <= 1, "request {i} frame {j}: pixels differ by {worst}");
        }
    }
    assert!(max_batch > 1, "the concurrent requests were never batched");
    s.stop().await.unwrap();
}

/// A client sliding its window by one frame pays for two new clips; the answer is the one a server
/// without the cache gives.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sliding_window_reuses_the_encoded_history() {
    let c = reqwest::Client::new();
    let stream: Vec<[f32; 2]> = (0..6).map(|t| [40.0 + 6.0 * t as f32, 50.0 - 3.0 * t as f32]).collect();
    let window = |s: usize| {
        let pts = &stream[s..s + 5];
        let frames: Vec<String> = pts
            .iter()
            .map(|p| base64::engine::general_purpose::STANDARD.encode(frame(p[0], p[1], false, 160, 90)))
            .collect();
        json!({"frames": frames, "points": pts, "return_frames": false})
    };
    let (cached, url) = start(args()).await;
    let mut answers = Vec::new();
    for (s, encoded, reused) in [(0, 5, 0), (1, 2, 3), (1, 0, 5)] {
        let (status, v) = post_json(&c, &url, &window(s)).await;
        assert_eq!(status, 200, "{v}");
        assert_eq!(
            v["history_steps"],
            json!({"encoded": encoded, "reused": reused}),
            "window {s}"
        );
        answers.push(v);
    }
    cached.stop().await.unwrap();
    let mut a = args();
    a.step_cache = 0;
    let (plain, url) = start(a).await;
    let (status, v) = post_json(&c, &url, &window(1)).await;
    assert_eq!(status, 200);
    assert_eq!(v["history_steps"], json!({"encoded": 5, "reused": 0}));
    for answer in &answers[1..] {
        for (pa, pb) in answer["trajectory"]
            .as_array()
            .unwrap()
            .iter()
            .zip(v["trajectory"].as_array().unwrap())
        {
            for key in ["x_norm", "y_norm"] {
                let d = (pa[key].as_f64().unwrap() - pb[key].as_f64().unwrap()).abs();
                assert!(d < 1e-5, "{key} differs by {d} with the cache");
            }
        }
    }
    plain.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bearer_token_guards_every_route_but_health() {
    let mut a = args();
    a.api_key = Some("s3cret".into());
    let (s, url) = start(a).await;
    let c = reqwest::Client::new();
    assert_eq!(c.get(format!("{url}/health")).send().await.unwrap().status(), 200);
    expect_error(
        c.get(format!("{url}/info")).send().await.unwrap(),
        401,
        "unauthorized",
        "no token",
    )
    .await;
    expect_error(
        c.get(format!("{url}/info")).bearer_auth("wrong").send().await.unwrap(),
        401,
        "unauthorized",
        "wrong token",
    )
    .await;
    expect_error(
        c.post(format!("{url}/forecast")).json(&body()).send().await.unwrap(),
        401,
        "unauthorized",
        "forecast without token",
    )
    .await;
    assert_eq!(
        c.get(format!("{url}/info"))
            .bearer_auth("s3cret")
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_past_its_timeout_gets_504() {
    let mut a = args();
    a.request_timeout_s = 0.001;
    let (s, url) = start(a).await;
    let c = reqwest::Client::new();
    expect_error(
        c.post(format!("{url}/forecast")).json(&body()).send().await.unwrap(),
        504,
        "timeout",
        "timeout",
    )
    .await;
    assert_eq!(c.get(format!("{url}/health")).send().await.unwrap().status(), 200);
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn info_and_metrics_report_the_model_and_the_traffic() {
    let (s, url) = start(args()).await;
    let c = reqwest::Client::new();
    let info: Value = c.get(format!("{url}/info")).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["model"]["preset"], "tiny");
    assert_eq!(
        (
            info["input_size"].as_u64(),
            info["history"].as_u64(),
            info["chunk"].as_u64(),
            info["horizon"].as_u64()
        ),
        (Some(128), Some(5), Some(3), Some(15))
    );
    assert_eq!(info["modes"], json!(["chunked", "oneshot"]));
    assert_eq!(
        (info["device"].as_str(), info["precision"].as_str()),
        (Some("cpu"), Some("f32"))
    );
    let (status, _) = post_json(&c, &url, &body()).await;
    assert_eq!(status, 200);
    let text = c
        .get(format!("{url}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    for needle in [
        "surgwam_requests_total{route=\"/forecast\",status=\"200\"}",
        "surgwam_stage_seconds_bucket{stage=\"encode\"",
        "surgwam_stage_seconds_bucket{stage=\"rollout\"",
        "surgwam_stage_seconds_bucket{stage=\"decode\"",
        "surgwam_queue_depth",
        "surgwam_batch_size_bucket",
    ] {
        assert!(text.contains(needle), "metrics lack {needle}:\n{text}");
    }
    s.stop().await.unwrap();
}

/// Collects every key path of a JSON value (arrays contribute their first element).
fn json_keys(v: &Value, prefix: &str, out: &mut std::collections::BTreeSet<String>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let p = format!("{prefix}/{k}");
                out.insert(p.clone());
                json_keys(x, &p, out);
            }
        }
        Value::Array(a) => {
            if let Some(x) = a.first() {
                json_keys(x, &format!("{prefix}[]"), out);
            }
        }
        _ => {}
    }
}

/// The same key paths as the OpenAPI schema describes them.
fn schema_keys(doc: &Value, schema: &Value, prefix: &str, out: &mut std::collections::BTreeSet<String>) {
    let schema = match schema.get("$ref").and_then(Value::as_str) {
        Some(r) => &doc["components"]["schemas"][r.rsplit('/').next().unwrap()],
        None => schema,
    };
    if let Some(props) = schema.get("properties").and_then(Value::as_object) {
        for (k, s) in props {
            let p = format!("{prefix}/{k}");
            out.insert(p.clone());
            schema_keys(doc, s, &p, out);
        }
    }
    if let Some(items) = schema.get("items") {
        schema_keys(doc, items, &format!("{prefix}[]"), out);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openapi_document_matches_the_routes_and_the_responses() {
    let file = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi.yaml")).unwrap();
    let doc: Value = serde_norway::from_str(&file).unwrap();
    let paths = doc["paths"].as_object().unwrap();
    let documented: std::collections::BTreeSet<(String, String)> = paths
        .iter()
        .flat_map(|(p, ops)| ops.as_object().unwrap().keys().map(move |m| (m.clone(), p.clone())))
        .collect();
    let served: std::collections::BTreeSet<(String, String)> = server::http::ROUTES
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(documented, served, "openapi.yaml paths drifted from the router");

    // A model with weights files, so that every field of the identity is present.
    let (mut model, _) = WorldModel::random(&ModelConfig::tiny(), &Device::Cpu).unwrap();
    model.weights_sha256 = vec![("encoder.safetensors".into(), "0".repeat(64))];
    let (s, url) = start_model(args(), model).await;
    let c = reqwest::Client::new();
    let served_doc = c
        .get(format!("{url}/openapi.yaml"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(
        served_doc, file,
        "GET /openapi.yaml must serve the repository's openapi.yaml"
    );
    for route in ["/health", "/info", "/metrics", "/openapi.yaml"] {
        assert_eq!(
            c.get(format!("{url}{route}")).send().await.unwrap().status(),
            200,
            "{route}"
        );
    }

    let (_, forecast) = post_json(&c, &url, &body()).await;
    let info: Value = c.get(format!("{url}/info")).send().await.unwrap().json().await.unwrap();
    for (value, schema) in [(&forecast, "ForecastResponse"), (&info, "ModelInfo")] {
        let (mut got, mut want) = (Default::default(), Default::default());
        json_keys(value, "", &mut got);
        schema_keys(&doc, &doc["components"]["schemas"][schema], "", &mut want);
        assert_eq!(got, want, "{schema}: the response and openapi.yaml disagree");
    }
    let mut req_want = std::collections::BTreeSet::new();
    schema_keys(
        &doc,
        &doc["components"]["schemas"]["ForecastRequest"],
        "",
        &mut req_want,
    );
    let full = json!({"frames": frames_b64(), "points": points(), "mode": "chunked", "horizon": 3, "return_frames": false, "output_size": "model"});
    let mut req_got = std::collections::BTreeSet::new();
    json_keys(&full, "", &mut req_got);
    req_got.retain(|k| !k.starts_with("/points[]"));
    req_want.retain(|k| !k.starts_with("/points[]"));
    assert_eq!(
        req_got, req_want,
        "ForecastRequest schema drifted from the accepted fields"
    );
    let (status, v) = post_json(&c, &url, &full).await;
    assert_eq!(status, 200, "{v}");
    s.stop().await.unwrap();
}

#[tokio::test]
async fn a_cut_frame_an_empty_key_and_a_missing_mode_get_clear_errors() {
    let client = reqwest::Client::new();
    // An empty API key would turn authentication off: the server refuses to start.
    let (model, _) = WorldModel::random(&ModelConfig::tiny(), &Device::Cpu).unwrap();
    let err = server::start(
        &ServeSettings {
            api_key: Some(String::new()),
            ..args()
        },
        model,
        false,
    )
    .await
    .err()
    .expect("an empty key must not start");
    assert!(format!("{err:#}").contains("empty"), "{err:#}");

    // A model without a chunked predictor: the default request runs one-shot, chunked is a 422
    // naming what exists.
    let (mut model, _) = WorldModel::random(&ModelConfig::tiny(), &Device::Cpu).unwrap();
    model.chunked = None;
    let (s, url) = start_model(args(), model).await;
    let (status, v) = post_json(
        &client,
        &url,
        &json!({"frames": frames_b64(), "points": points(), "return_frames": false}),
    )
    .await;
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["trajectory"].as_array().map(|a| a.len()), Some(15), "{v}");
    let (status, v) = post_json(
        &client,
        &url,
        &json!({"frames": frames_b64(), "points": points(), "mode": "chunked"}),
    )
    .await;
    assert_eq!((status, v["error_type"].as_str()), (422, Some("validation")), "{v}");
    assert!(v["error"].as_str().unwrap().contains("this model has oneshot"), "{v}");

    // A PNG cut short is refused, naming the frame.
    let mut frames = frames_b64();
    let whole = frame(10.0, 10.0, false, 160, 90);
    frames[2] = base64::engine::general_purpose::STANDARD.encode(&whole[..whole.len() - 30]);
    let (status, v) = post_json(&client, &url, &json!({"frames": frames, "points": points()})).await;
    assert_eq!(status, 422, "{v}");
    let msg = v["error"].as_str().unwrap();
    assert!(msg.contains("frame 2") && msg.contains("cut short"), "{v}");
    s.stop().await.unwrap();
}

/// A random tiny model whose chunked trajectory head has every weight set to `value`: finite weights
/// whose forecast grows without bound.
fn model_with_trajectory_weights(value: f64) -> WorldModel {
    let (model, vars) = WorldModel::random(&ModelConfig::tiny(), &Device::Cpu).unwrap();
    for (name, var) in vars.chunked.data().lock().unwrap().iter() {
        if name.starts_with("traj_head.mlp") && name.ends_with("weight") {
            var.set(&var.as_tensor().affine(0.0, value).unwrap()).unwrap();
        }
    }
    model
}

#[tokio::test]
async fn a_model_that_computes_infinity_answers_500_not_null_points() {
    // Finite weights whose forecast overflows.
    let model = model_with_trajectory_weights(1e38);
    let (s, url) = start_model(args(), model).await;
    let (status, v) = post_json(&reqwest::Client::new(), &url, &body()).await;
    assert_eq!(
        (status, v["error_type"].as_str()),
        (500, Some("non_finite_output")),
        "{v}"
    );
    assert!(v["error"].as_str().unwrap().contains("non-finite"), "{v}");
    s.stop().await.unwrap();
}

/// A PNG whose header declares `w` x `h` pixels, with no image data: what a decompression bomb's
/// header looks like (nothing past it is read).
fn png_header_only(w: u32, h: u32) -> Vec<u8> {
    let mut out = vec![0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];
    let mut chunk = |kind: &[u8], data: &[u8]| {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend_from_slice(data);
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc32fast::hash(&body).to_be_bytes());
    };
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]); // 8-bit RGB
    chunk(b"IHDR", &ihdr);
    chunk(b"IEND", &[]);
    out
}

#[tokio::test]
async fn frame_sizes_are_bounded_from_the_header_before_any_decoding() {
    let client = reqwest::Client::new();
    let (s, url) = start(ServeSettings {
        max_output_pixels: 10_000,
        ..args()
    })
    .await;
    let with_frame = |bytes: Vec<u8>| {
        let mut frames = frames_b64();
        frames[0] = base64::engine::general_purpose::STANDARD.encode(bytes);
        json!({"frames": frames, "points": points()})
    };
    let started = std::time::Instant::now();
    let (status, v) = post_json(&client, &url, &with_frame(png_header_only(13_000, 13_000))).await;
    assert_eq!(
        (status, v["error_type"].as_str()),
        (413, Some("frame_too_large")),
        "{v}"
    );
    let msg = v["error"].as_str().unwrap();
    assert!(msg.contains("13000x13000") && msg.contains("16777216"), "{v}");
    // Refused from 41 bytes of header: no 169-megapixel decode happened.
    assert!(started.elapsed() < Duration::from_secs(5));

    let (status, v) = post_json(&client, &url, &with_frame(frame(0.0, 0.0, false, 1, 1))).await;
    assert_eq!(status, 422, "{v}");
    assert!(v["error"].as_str().unwrap().contains("at least 16 pixels"), "{v}");

    // 160 x 90 = 14,400 pixels: over this server's output limit of 10,000 for output_size=input only.
    let mut b = body();
    b["output_size"] = json!("input");
    b["return_frames"] = json!(true);
    let (status, v) = post_json(&client, &url, &b).await;
    assert_eq!(status, 422, "{v}");
    assert!(v["error"].as_str().unwrap().contains("--max-output-pixels"), "{v}");
    let (status, v) = post_json(&client, &url, &body()).await;
    assert_eq!(status, 200, "{v}");
    s.stop().await.unwrap();
}

#[tokio::test]
async fn every_response_carries_a_request_id_the_client_may_choose() {
    let (s, url) = start(args()).await;
    let c = reqwest::Client::new();
    let r = c
        .get(format!("{url}/health"))
        .header("x-request-id", "trace-42")
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["x-request-id"], "trace-42");
    // Made by the server when absent (or unusable), and different per request.
    let id = |r: &reqwest::Response| r.headers()["x-request-id"].to_str().unwrap().to_string();
    let a = c.get(format!("{url}/health")).send().await.unwrap();
    let b = c.get(format!("{url}/nope")).send().await.unwrap();
    assert_eq!(b.status(), 404);
    assert!(!id(&a).is_empty() && id(&a) != id(&b), "{} {}", id(&a), id(&b));
    let bad = c
        .get(format!("{url}/health"))
        .header("x-request-id", "x".repeat(500))
        .send()
        .await
        .unwrap();
    assert!(id(&bad).len() < 100);
    s.stop().await.unwrap();
}

/// Opens a connection that sends a forecast request's headers, promising `len` body bytes, and then
/// only 10 of them (blocking I/O: the test's tokio has no io-util).
fn stalled_request(addr: std::net::SocketAddr, len: usize) -> std::net::TcpStream {
    use std::io::Write;
    let mut conn = std::net::TcpStream::connect(addr).unwrap();
    let head = format!(
        "POST /forecast HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {len}\r\n\r\n{{\"frames\":"
    );
    conn.write_all(head.as_bytes()).unwrap();
    conn
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_overloaded_server_answers_429_before_reading_and_a_stalled_body_gets_504() {
    let (s, url) = start(ServeSettings {
        queue_capacity: 1,
        max_batch_size: 1,
        request_timeout_s: 3.0,
        ..args()
    })
    .await;
    // Two clients that never finish their bodies take both admission slots (queue 1 + batch 1).
    let stalled: Vec<std::net::TcpStream> = (0..2).map(|_| stalled_request(s.addr, 100_000)).collect();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let started = std::time::Instant::now();
    let (status, v) = post_json(&reqwest::Client::new(), &url, &body()).await;
    assert_eq!((status, v["error_type"].as_str()), (429, Some("overloaded")), "{v}");
    assert!(
        started.elapsed() < Duration::from_secs(1),
        "the 429 was not cheap: {:?}",
        started.elapsed()
    );
    // The stalled bodies are cut off by the request timeout, not left hanging.
    let answers = tokio::task::spawn_blocking(move || {
        stalled
            .into_iter()
            .map(|mut conn| {
                use std::io::Read;
                conn.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
                let mut buf = vec![0u8; 4096];
                let n = conn
                    .read(&mut buf)
                    .expect("a stalled body must not hang past the request timeout");
                String::from_utf8_lossy(&buf[..n]).into_owned()
            })
            .collect::<Vec<_>>()
    })
    .await
    .unwrap();
    for text in answers {
        assert!(text.starts_with("HTTP/1.1 504"), "{text}");
    }
    // And the server serves again. A forecast on a loaded machine can itself take longer than this
    // test's short timeout, so a 504 is retried: what must not happen is a 429 (slots still held) or a hang.
    let mut answer = (0, serde_json::Value::Null);
    for _ in 0..5 {
        answer = post_json(&reqwest::Client::new(), &url, &body()).await;
        if answer.0 != 504 {
            break;
        }
    }
    assert_eq!(answer.0, 200, "{}", answer.1);
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stuck_client_does_not_keep_the_server_alive_past_the_shutdown_deadline() {
    let (s, _url) = start(ServeSettings {
        shutdown_timeout_s: 1.0,
        ..args()
    })
    .await;
    let _stuck = stalled_request(s.addr, 100_000);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let started = std::time::Instant::now();
    tokio::time::timeout(Duration::from_secs(10), s.stop())
        .await
        .expect("the server waited for a stuck client past its shutdown deadline")
        .unwrap();
    assert!(
        started.elapsed() >= Duration::from_millis(900),
        "{:?}",
        started.elapsed()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_the_limit_wait_for_a_free_slot() {
    let (s, url) = start(ServeSettings {
        max_connections: 1,
        request_timeout_s: 2.0,
        ..args()
    })
    .await;
    // One client holds the only slot until its request times out (2 s) and the server closes it.
    let stuck = stalled_request(s.addr, 100_000);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let started = std::time::Instant::now();
    let r = reqwest::Client::new()
        .get(format!("{url}/health"))
        .timeout(Duration::from_secs(20))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let waited = started.elapsed();
    assert!(
        waited >= Duration::from_millis(1200),
        "the second connection did not wait: {waited:?}"
    );
    drop(stuck);
    s.stop().await.unwrap();
}

/// Opens a connection that sends the start of a request's headers and never finishes them
/// (slowloris).
fn unfinished_headers(addr: std::net::SocketAddr) -> std::net::TcpStream {
    use std::io::Write;
    let mut conn = std::net::TcpStream::connect(addr).unwrap();
    conn.write_all(b"GET /health HTTP/1.1\r\nHost: x\r\nX-Slow: ").unwrap();
    conn
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_clients_neither_lock_out_a_fast_one_nor_outstay_the_header_deadline() {
    use std::io::Read;
    let (s, url) = start(ServeSettings {
        max_connections: 8,
        header_read_timeout_s: 4.0,
        ..args()
    })
    .await;
    // Five times as many slow clients as there are connections: the older ones are closed to make room.
    let slow: Vec<_> = (0..40).map(|_| unfinished_headers(s.addr)).collect();
    let connected = std::time::Instant::now();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let client = reqwest::Client::new();
    for _ in 0..3 {
        let r = client
            .get(format!("{url}/health"))
            .timeout(Duration::from_secs(5))
            .send()
            .await
            .expect("slow clients kept a fast one out");
        assert_eq!(r.status(), 200);
    }
    // Served by making room, not by waiting for the slow clients' deadline to free connections.
    assert!(
        connected.elapsed() < Duration::from_secs(4),
        "the fast client waited for the header deadline: {:?}",
        connected.elapsed()
    );
    // A slow client still open when its header deadline passes is closed by the server.
    let mut last = unfinished_headers(s.addr);
    last.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let started = std::time::Instant::now();
    let mut buf = [0u8; 512];
    let read = tokio::task::spawn_blocking(move || last.read(&mut buf).map(|n| (n, buf)))
        .await
        .unwrap();
    let waited = started.elapsed();
    match read {
        Ok((n, buf)) => assert!(
            n == 0 || String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 408"),
            "{}",
            String::from_utf8_lossy(&buf[..n])
        ),
        Err(e) => assert!(
            !matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut),
            "the server kept a connection with unfinished headers open for {waited:?}"
        ),
    }
    assert!(
        waited >= Duration::from_millis(3500),
        "closed before its deadline: {waited:?}"
    );
    drop(slow);
    s.stop().await.unwrap();
}

/// Reads a streamed forecast line by line: each line with the time it arrived since `sent`.
async fn ndjson_lines(mut r: reqwest::Response, sent: std::time::Instant) -> Vec<(Value, Duration)> {
    let (mut lines, mut pending) = (Vec::new(), Vec::<u8>::new());
    while let Some(bytes) = r.chunk().await.unwrap() {
        pending.extend_from_slice(&bytes);
        while let Some(end) = pending.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = pending.drain(..=end).collect();
            lines.push((serde_json::from_slice(&line).unwrap(), sent.elapsed()));
        }
    }
    assert!(pending.is_empty(), "the stream ended inside a line");
    lines
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_streamed_forecast_sends_each_chunk_as_it_is_ready_and_equals_the_whole_one() {
    let (s, url) = start(args()).await;
    let client = reqwest::Client::new();
    for mode in ["chunked", "oneshot"] {
        let mut req = body();
        req["mode"] = json!(mode);
        let (status, whole) = post_json(&client, &url, &req).await;
        assert_eq!(status, 200, "{whole}");
        let sent = std::time::Instant::now();
        let r = client
            .post(format!("{url}/forecast"))
            .header("accept", "application/x-ndjson")
            .json(&req)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(r.headers()["content-type"], "application/x-ndjson");
        let lines = ndjson_lines(r, sent).await;
        assert_eq!(lines.len(), 6, "five chunks and the done line");
        let (mut trajectory, mut frames) = (Vec::new(), Vec::new());
        for (i, (line, _)) in lines[..5].iter().enumerate() {
            assert_eq!(line["type"], "chunk", "{line}");
            assert_eq!(line["chunk"], i + 1, "in order");
            trajectory.extend(line["trajectory"].as_array().unwrap().iter().cloned());
            frames.extend(line["frames"].as_array().unwrap().iter().cloned());
        }
        assert_eq!(Value::Array(trajectory), whole["trajectory"], "{mode}");
        assert_eq!(Value::Array(frames), whole["frames"], "{mode}");
        let (done, _) = &lines[5];
        assert_eq!(done["type"], "done");
        assert_eq!(done["model"], whole["model"]);
        assert_eq!((&done["mode"], &done["horizon"]), (&whole["mode"], &whole["horizon"]));
        assert!(done.get("trajectory").is_none());
        // Sent as it was ready: the first line reached the client before the server had finished.
        let first_arrived_ms = lines[0].1.as_secs_f64() * 1e3;
        let finished_ms = done["timings_ms"]["total"].as_f64().unwrap();
        assert!(
            first_arrived_ms < finished_ms,
            "{mode}: the first line arrived after {first_arrived_ms:.1} ms, the forecast finished after {finished_ms:.1} ms"
        );
    }
    // An error before the first line keeps its status and shape.
    let mut bad = body();
    bad["points"] = json!([[0.5, 0.5]]);
    let r = client
        .post(format!("{url}/forecast"))
        .header("accept", "application/x-ndjson")
        .json(&bad)
        .send()
        .await
        .unwrap();
    expect_error(r, 422, "validation", "streamed, one point").await;
    s.stop().await.unwrap();
}

#[tokio::test]
async fn a_stream_that_fails_after_its_first_line_ends_with_an_error_line() {
    // Finite weights whose first chunk is finite and huge, so that the second overflows.
    let model = model_with_trajectory_weights(1e15);
    let (s, url) = start_model(args(), model).await;
    let r = reqwest::Client::new()
        .post(format!("{url}/forecast"))
        .header("accept", "application/x-ndjson")
        .json(&body())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let lines = ndjson_lines(r, std::time::Instant::now()).await;
    assert!(lines.len() >= 2, "{lines:?}");
    assert_eq!(lines[0].0["type"], "chunk");
    let (last, _) = lines.last().unwrap();
    assert_eq!(
        (last["type"].as_str(), last["error_type"].as_str()),
        (Some("error"), Some("non_finite_output")),
        "{last}"
    );
    assert!(lines[..lines.len() - 1].iter().all(|(l, _)| l["type"] == "chunk"));
    s.stop().await.unwrap();
}

mod live {
    use super::*;
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;

    type Socket = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

    async fn connect(url: &str, query: &str) -> Socket {
        let ws = url.replace("http://", "ws://");
        tokio_tungstenite::connect_async(format!("{ws}/live{query}"))
            .await
            .unwrap()
            .0
    }

    fn frame_message(i: usize) -> Message {
        let p = [40.0 + 6.0 * i as f32, 30.0 + 3.0 * i as f32];
        let png = base64::engine::general_purpose::STANDARD.encode(frame(p[0], p[1], false, 160, 90));
        Message::text(json!({"frame": png, "point": p}).to_string())
    }

    async fn reply(socket: &mut Socket) -> Value {
        loop {
            match tokio::time::timeout(Duration::from_secs(60), socket.next())
                .await
                .unwrap()
            {
                Some(Ok(Message::Text(t))) => return serde_json::from_str(t.as_str()).unwrap(),
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
                other => panic!("expected a text message, got {other:?}"),
            }
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_live_session_answers_every_frame_from_the_fifth_with_a_forecast() {
        let (s, url) = start(args()).await;
        let (status, whole) = post_json(&reqwest::Client::new(), &url, &body()).await;
        assert_eq!(status, 200, "{whole}");
        let mut socket = connect(&url, "?return_frames=true").await;
        for i in 0..8 {
            socket.send(frame_message(i)).await.unwrap();
            let r = reply(&mut socket).await;
            assert_eq!(r["frame"], i + 1, "{r}");
            if i < 4 {
                assert_eq!(
                    (r["type"].as_str(), r["needed"].as_u64()),
                    (Some("buffering"), Some(5)),
                    "{r}"
                );
                continue;
            }
            assert_eq!(r["type"], "forecast", "{r}");
            assert_eq!(r["trajectory"].as_array().unwrap().len(), 15);
            assert_eq!(r["frames"].as_array().unwrap().len(), 15);
            if i == 4 {
                // The same five frames and points as the /forecast request: the same forecast.
                assert_eq!(r["trajectory"], whole["trajectory"]);
                assert_eq!(r["frames"], whole["frames"]);
            } else {
                // Each history step is encoded once: only the newest clip is new.
                assert!(r["history_steps"]["reused"].as_u64().unwrap() >= 3, "{r}");
            }
        }
        // A refused frame is answered with the error shape and dropped; the session goes on.
        socket
            .send(Message::text(r#"{"frame": "not base64!", "point": [1, 1]}"#))
            .await
            .unwrap();
        let r = reply(&mut socket).await;
        assert_eq!(
            (r["type"].as_str(), r["error_type"].as_str()),
            (Some("error"), Some("validation")),
            "{r}"
        );
        let off_frame = json!({"frame": frames_b64()[0], "point": [500.0, 1.0]}).to_string();
        socket.send(Message::text(off_frame)).await.unwrap();
        let r = reply(&mut socket).await;
        assert_eq!(r["error_type"], "validation", "{r}");
        socket.send(frame_message(8)).await.unwrap();
        let r = reply(&mut socket).await;
        assert_eq!(
            (r["type"].as_str(), r["frame"].as_u64()),
            (Some("forecast"), Some(11)),
            "{r}"
        );
        socket.close(None).await.unwrap();
        s.stop().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn live_sessions_are_limited_checked_and_closed_when_idle() {
        let (s, url) = start(ServeSettings {
            max_live_sessions: 1,
            live_idle_timeout_s: 1.0,
            ..args()
        })
        .await;
        let ws = url.replace("http://", "ws://");
        // Bad options are refused before the upgrade, in the error shape.
        match tokio_tungstenite::connect_async(format!("{ws}/live?horizon=4")).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status(), 422),
            other => panic!("expected 422, got {other:?}"),
        }
        let mut first = connect(&url, "").await;
        match tokio_tungstenite::connect_async(format!("{ws}/live")).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status(), 429),
            other => panic!("a second session beyond the limit of one: expected 429, got {other:?}"),
        }
        // Silent for longer than the idle timeout: closed with 1001.
        match tokio::time::timeout(Duration::from_secs(20), first.next())
            .await
            .unwrap()
        {
            Some(Ok(Message::Close(Some(frame)))) => {
                assert_eq!(u16::from(frame.code), 1001);
                assert_eq!(frame.reason.as_str(), "idle");
            }
            other => panic!("expected a close frame, got {other:?}"),
        }
        drop(first);
        // Its slot is free again.
        tokio::time::sleep(Duration::from_millis(200)).await;
        let mut again = connect(&url, "").await;
        again.send(frame_message(0)).await.unwrap();
        assert_eq!(reply(&mut again).await["type"], "buffering");
        s.stop().await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_without_an_upgrade_or_with_a_bad_query_gets_the_error_shape() {
    let (s, url) = start(args()).await;
    let client = reqwest::Client::new();
    let r = client.get(format!("{url}/live")).send().await.unwrap();
    expect_error(r, 426, "upgrade_required", "plain GET /live").await;
    let r = client.get(format!("{url}/live?mode=sideways")).send().await.unwrap();
    expect_error(r, 422, "validation", "GET /live with a bad mode").await;
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_page_and_its_example_are_served_from_the_binary() {
    let (s, url) = start(args()).await;
    let client = reqwest::Client::new();
    let r = client.get(format!("{url}/")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    let page = r.text().await.unwrap();
    assert!(page.contains("surgwam forecast demo") && page.contains("fetch(\"forecast\""));
    assert!(
        !page.contains("http://") && !page.contains("https://"),
        "the page fetches nothing from elsewhere"
    );
    let ex: Value = client
        .get(format!("{url}/demo/example.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let (status, v) = post_json(&client, &url, &ex).await;
    assert_eq!(status, 200, "the bundled example is a valid request: {v}");
    assert_eq!(v["input_size"], json!({"width": 480, "height": 270}));
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn memory_kept_for_a_burst_is_handed_back_once_the_server_is_idle() {
    let (s, url) = start(args()).await;
    let client = reqwest::Client::new();
    let releases = |text: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix("surgwam_idle_memory_releases_total "))
            .map_or(0.0, |v| v.trim().parse::<f64>().unwrap())
    };
    let metrics_url = format!("{url}/metrics");
    let metrics = || async {
        let r = client.get(&metrics_url).send().await.unwrap();
        r.text().await.unwrap()
    };
    let before = releases(&metrics().await);
    let request = body();
    let burst: Vec<_> = (0..4).map(|_| post_json(&client, &url, &request)).collect();
    for (status, v) in futures_util::future::join_all(burst).await {
        assert_eq!(status, 200, "{v}");
    }
    // Idle for two ticks of a second: the release runs once.
    tokio::time::sleep(Duration::from_millis(3500)).await;
    let after = releases(&metrics().await);
    assert!(
        after > before,
        "no idle memory release after a burst ({before} -> {after})"
    );
    s.stop().await.unwrap();
}
