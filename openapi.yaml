openapi: 3.0.3
info:
  title: surgwam forecast service
  version: 0.1.0
  description: |
    Joint visual-state and instrument-trajectory forecasting (Towards Surgical World-Action Modeling).
    From five past endoscopic frames and the five matching instrument points, POST /forecast runs the
    model's rollout (five chunks of three by default) and returns the predicted trajectory and frames.
    Every error has the same JSON shape, Error. An unknown route answers 404 and a known route with
    another method 405, in that shape too. Every response carries x-request-id (the client's, when it
    sends a usable one). With --api-key, every route but /health needs the bearer token.
servers:
  - url: http://127.0.0.1:8080
security:
  - {}
  - bearerAuth: []
paths:
  /:
    get:
      summary: The demo page (HTML, served from the binary; no authentication).
      operationId: demo
      security: []
      responses:
        '200':
          description: The page.
          content:
            text/html:
              schema: {type: string}
  /demo/example.json:
    get:
      summary: The bundled example request (five frames and points) the demo page loads.
      operationId: demoExample
      security: []
      responses:
        '200':
          description: The example.
          content:
            application/json:
              schema:
                type: object
                required: [frames, points]
                properties:
                  frames:
                    type: array
                    items: {type: string, format: byte}
                  points:
                    type: array
                    items:
                      type: array
                      items: {type: number}
  /forecast:
    post:
      summary: Forecast future frames and instrument points from five history frames and points.
      operationId: forecast
      description: >-
        With `Accept: application/x-ndjson` the forecast is streamed: one JSON line (StreamLine) per
        chunk of three steps, each sent as soon as it is predicted and decoded, then a `done` line with
        the model identity and the totals. The chunks' trajectories and frames, concatenated, are the
        unstreamed response's. An error before the first line keeps its status and Error shape; one
        after it is the last line, of type `error`. The x-*-time-ms headers are absent from a stream.
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/ForecastRequest'
          multipart/form-data:
            schema:
              $ref: '#/components/schemas/ForecastMultipart'
            encoding:
              frame:
                contentType: image/png, image/jpeg
      responses:
        '200':
          description: The forecast (or, with Accept application/x-ndjson, its stream of lines).
          headers:
            x-queue-time-ms: {schema: {type: number}, description: Time waiting for the model.}
            x-encode-time-ms: {schema: {type: number}, description: Encoder time of the batch.}
            x-rollout-time-ms: {schema: {type: number}, description: Predictor rollout time of the batch.}
            x-decode-time-ms: {schema: {type: number}, description: Decoder time of the batch.}
            x-total-time-ms: {schema: {type: number}, description: Arrival to response.}
            x-batch-size: {schema: {type: integer}, description: Requests run through the model together.}
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ForecastResponse'
            application/x-ndjson:
              schema:
                $ref: '#/components/schemas/StreamLine'
        '400': {$ref: '#/components/responses/Error'}
        '401': {$ref: '#/components/responses/Error'}
        '413': {$ref: '#/components/responses/Error'}
        '415': {$ref: '#/components/responses/Error'}
        '422': {$ref: '#/components/responses/Error'}
        '429':
          description: The request queue is full; retry after the given number of seconds.
          headers:
            Retry-After: {schema: {type: integer}}
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}
        '500': {$ref: '#/components/responses/Error'}
        '504': {$ref: '#/components/responses/Error'}
  /live:
    get:
      summary: A live-video session over WebSocket; a forecast for every frame from the fifth on.
      operationId: live
      description: >-
        Upgrades to a WebSocket. The client sends one text message per frame,
        {"frame": "<base64 PNG or JPEG>", "point": [x, y]} (pixels of that frame; every frame of a
        session has one size). The server answers each with one text message: {"type": "buffering",
        "frame": n, "needed": 5} until five frames are in, then {"type": "forecast", "frame": n, ...}
        with the fields of ForecastResponse, from the latest five frames. A refused frame gets
        {"type": "error", "frame": n, "error": ..., "error_type": ...} and is dropped; the session goes
        on. Options are given once, in the query. Each frame is decoded once and each history step
        encoded once (step cache). At most --max-live-sessions sessions are open (429 beyond); a session
        silent for --live-idle-timeout-s is closed with code 1001, reason "idle".
      parameters:
        - {name: mode, in: query, required: false, schema: {type: string, enum: [chunked, oneshot]}}
        - {name: horizon, in: query, required: false, schema: {type: integer, minimum: 3, maximum: 15, multipleOf: 3}}
        - {name: return_frames, in: query, required: false, schema: {type: string, enum: ['true', 'false', '1', '0']}}
        - {name: output_size, in: query, required: false, schema: {type: string, enum: [model, input]}}
      responses:
        '101':
          description: Switched to the WebSocket protocol.
        '401': {$ref: '#/components/responses/Error'}
        '422': {$ref: '#/components/responses/Error'}
        '426':
          description: Not a WebSocket upgrade request (error_type upgrade_required).
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}
        '429':
          description: Every live session is taken; retry later.
          headers:
            Retry-After: {schema: {type: integer}}
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Error'}
  /health:
    get:
      summary: Liveness of the service and its model worker (never needs a token).
      operationId: health
      security: []
      responses:
        '200':
          description: Healthy.
          content:
            application/json:
              schema:
                type: object
                required: [status]
                properties:
                  status: {type: string, enum: [ok]}
        '503': {$ref: '#/components/responses/Error'}
  /info:
    get:
      summary: The served model.
      operationId: info
      responses:
        '200':
          description: Model information.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelInfo'
        '401': {$ref: '#/components/responses/Error'}
  /metrics:
    get:
      summary: Prometheus metrics (requests by route and status, stage latency histograms, queue depth, batch sizes).
      operationId: metrics
      responses:
        '200':
          description: Prometheus text exposition format.
          content:
            text/plain:
              schema: {type: string}
        '401': {$ref: '#/components/responses/Error'}
  /openapi.yaml:
    get:
      summary: This document.
      operationId: openapi
      responses:
        '200':
          description: The OpenAPI document (YAML; a parser reads it as an object).
          content:
            application/yaml:
              schema: {type: object}
        '401': {$ref: '#/components/responses/Error'}
components:
  securitySchemes:
    bearerAuth:
      type: http
      scheme: bearer
      description: Required on every route but /health when the server runs with --api-key (SURGWAM_API_KEY).
  responses:
    Error:
      description: An error; error_type says which kind.
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
  schemas:
    Error:
      type: object
      required: [error, error_type]
      properties:
        error: {type: string, description: What went wrong, for a person.}
        error_type:
          type: string
          enum: [validation, empty, bad_request, unsupported_media_type, payload_too_large, overloaded, timeout, unauthorized, not_found, method_not_allowed, unhealthy, backend, frame_too_large, non_finite_output, upgrade_required]
    ForecastRequest:
      type: object
      additionalProperties: false
      required: [frames, points]
      properties:
        frames:
          type: array
          minItems: 5
          maxItems: 5
          description: Five PNG or JPEG frames, base64 (a data URL prefix is accepted), oldest first, all of one size.
          items: {type: string, format: byte, minLength: 1}
        points:
          type: array
          minItems: 5
          maxItems: 5
          description: The instrument point [x, y] of each frame, in that frame's pixels, origin top-left; inside the frame.
          items:
            type: array
            minItems: 2
            maxItems: 2
            items: {type: number, minimum: 0}
        mode: {type: string, enum: [chunked, oneshot], default: chunked}
        horizon: {type: integer, minimum: 3, maximum: 15, multipleOf: 3, default: 15}
        return_frames: {type: boolean, default: true}
        output_size:
          type: string
          enum: [model, input]
          default: model
          description: Frames at the model's resolution, or resized (bicubic) to the input frames' size.
    ForecastMultipart:
      type: object
      additionalProperties: false
      required: [frame, points]
      properties:
        frame:
          type: array
          minItems: 5
          maxItems: 5
          description: Five `frame` file parts, oldest first.
          items: {type: string, format: binary}
        points:
          type: string
          description: 'JSON text of five [x, y] pairs in pixels, e.g. [[x,y],[x,y],[x,y],[x,y],[x,y]]'
          pattern: '^\s*\[\s*(\[\s*[0-9]+(\.[0-9]+)?\s*,\s*[0-9]+(\.[0-9]+)?\s*\]\s*,\s*){4}\[\s*[0-9]+(\.[0-9]+)?\s*,\s*[0-9]+(\.[0-9]+)?\s*\]\s*\]\s*$'
        mode: {type: string, enum: [chunked, oneshot]}
        horizon: {type: integer, minimum: 3, maximum: 15, multipleOf: 3}
        return_frames: {type: string, enum: ['true', 'false', '1', '0']}
        output_size: {type: string, enum: [model, input]}
    ModelIdentity:
      type: object
      required: [preset, weights_sha256, files, trained]
      properties:
        preset: {type: string}
        weights_sha256: {type: string, nullable: true, description: sha256 over the weights files' sha256 values in file-name order; null for an untrained model.}
        files:
          type: array
          items:
            type: object
            required: [file, sha256]
            properties:
              file: {type: string}
              sha256: {type: string}
        trained: {type: boolean, description: False when no trained weights were found and the model is randomly initialised.}
    TrajectoryPoint:
      type: object
      required: [step, x, y, x_norm, y_norm]
      properties:
        step: {type: integer, description: 1-based future step.}
        x: {type: number, description: Input-frame pixels.}
        y: {type: number}
        x_norm: {type: number, description: x / input width.}
        y_norm: {type: number, description: y / input height.}
    FrameOut:
      type: object
      required: [step, width, height, png_base64]
      properties:
        step: {type: integer}
        width: {type: integer}
        height: {type: integer}
        png_base64: {type: string, format: byte}
    Size:
      type: object
      required: [width, height]
      properties:
        width: {type: integer}
        height: {type: integer}
    TimingsMs:
      type: object
      required: [queue, encode, rollout, decode, total]
      properties:
        queue: {type: number}
        encode: {type: number}
        rollout: {type: number}
        decode: {type: number}
        total: {type: number}
    ForecastResponse:
      type: object
      required: [model, mode, horizon, input_size, trajectory, batch_size, history_steps, timings_ms]
      properties:
        model: {$ref: '#/components/schemas/ModelIdentity'}
        mode: {type: string, enum: [chunked, oneshot]}
        horizon: {type: integer}
        input_size: {$ref: '#/components/schemas/Size'}
        trajectory:
          type: array
          items: {$ref: '#/components/schemas/TrajectoryPoint'}
        frames:
          type: array
          description: Absent when return_frames is false.
          items: {$ref: '#/components/schemas/FrameOut'}
        batch_size: {type: integer}
        history_steps:
          type: object
          description: >-
            History steps of this request's batch encoded now, and taken from the step cache (clips seen
            in earlier requests, e.g. a sliding window; see --step-cache).
          required: [encoded, reused]
          properties:
            encoded: {type: integer}
            reused: {type: integer}
        timings_ms: {$ref: '#/components/schemas/TimingsMs'}
    StreamLine:
      description: One line of a streamed forecast; `type` says which.
      oneOf:
        - {$ref: '#/components/schemas/StreamChunk'}
        - {$ref: '#/components/schemas/StreamDone'}
        - {$ref: '#/components/schemas/StreamError'}
      discriminator:
        propertyName: type
        mapping:
          chunk: '#/components/schemas/StreamChunk'
          done: '#/components/schemas/StreamDone'
          error: '#/components/schemas/StreamError'
    StreamChunk:
      type: object
      required: [type, chunk, trajectory, timings_ms]
      properties:
        type: {type: string, enum: [chunk]}
        chunk: {type: integer, minimum: 1, description: 1-based chunk number; chunk c holds steps 3c-2 to 3c.}
        trajectory:
          type: array
          items: {$ref: '#/components/schemas/TrajectoryPoint'}
        frames:
          type: array
          description: Absent when return_frames is false.
          items: {$ref: '#/components/schemas/FrameOut'}
        timings_ms:
          allOf: [{$ref: '#/components/schemas/TimingsMs'}]
          description: The batch's stages so far; total is the time from arrival to this line.
    StreamDone:
      type: object
      required: [type, model, mode, horizon, input_size, batch_size, history_steps, timings_ms]
      properties:
        type: {type: string, enum: [done]}
        model: {$ref: '#/components/schemas/ModelIdentity'}
        mode: {type: string, enum: [chunked, oneshot]}
        horizon: {type: integer}
        input_size: {$ref: '#/components/schemas/Size'}
        batch_size: {type: integer}
        history_steps:
          type: object
          required: [encoded, reused]
          properties:
            encoded: {type: integer}
            reused: {type: integer}
        timings_ms: {$ref: '#/components/schemas/TimingsMs'}
    StreamError:
      type: object
      required: [type, error, error_type]
      properties:
        type: {type: string, enum: [error]}
        error: {type: string}
        error_type: {type: string}
    ModelInfo:
      type: object
      required: [model, input_size, history, chunk, horizon, modes, max_batch_size, device, precision, frame_composition]
      properties:
        model: {$ref: '#/components/schemas/ModelIdentity'}
        device: {type: string, description: 'Where the model computes: cpu or cuda:N.'}
        precision: {type: string, enum: [f32, bf16], description: 'Matmul precision that runs: serve --dtype, except that a bf16 request on a CPU without bf16 matmul units (AMX or AVX-512 BF16) runs f32.'}
        frame_composition: {type: string, enum: [direct, last_frame_residual, composer], description: 'How forecast latents become frames (the bundle''s decoder.composition): direct is the paper''s decoding; composer keeps the last observed frame where the forecast sees no change and moves its instrument with the forecast tip.'}
        input_size: {type: integer, description: Side of the square model input, in pixels.}
        history: {type: integer}
        chunk: {type: integer}
        horizon: {type: integer}
        modes:
          type: array
          items: {type: string}
        max_batch_size: {type: integer}
