openapi: 3.1.0
info:
  title: dbstereo-service
  description: Dense disparity and metric depth from rectified stereo pairs (DBStereo on onnxruntime).
    Errors are RFC 9457 application/problem+json with a stable `type`.
  version: 0.1.0
paths:
  /v1/disparity:
    post:
      tags:
      - inference
      summary: Dense disparity of a rectified pair (left view, pixels)
      operationId: disparity_v1_disparity_post
      parameters:
      - name: X-Request-Timeout-Ms
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          description: Shortens the request deadline (milliseconds)
          title: X-Request-Timeout-Ms
        description: Shortens the request deadline (milliseconds)
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              $ref: '#/components/schemas/Body_disparity_v1_disparity_post'
      responses:
        '200':
          description: 'png16: uint16, value = disparity x 256 (KITTI), 0 = invalid. npy: float32 H x
            W pixels, NaN = invalid. npz: float32 arrays disparity, confidence (where the model has it)
            and, on /v1/depth, depth. color: 8-bit RGB PNG, turbo colour map, black = invalid.'
          content:
            image/png:
              schema:
                type: string
                format: binary
            application/x-npy:
              schema:
                type: string
                format: binary
            application/x-npz:
              schema:
                type: string
                format: binary
          headers:
            Server-Timing:
              schema:
                type: string
            X-Request-ID:
              schema:
                type: string
            X-Model-Name:
              schema:
                type: string
            X-Model-Version:
              schema:
                type: string
            X-Quality:
              schema:
                type: string
                enum:
                - fast
                - balanced
                - best
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid-image
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unknown-model
        '406':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not-acceptable
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: payload-too-large / image-too-large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported-media-type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing-field / invalid-parameter / unknown-field / shape-mismatch / confidence-unavailable
            / quality-unavailable
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not-ready / queue-full
        '504':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: deadline-exceeded
  /v1/depth:
    post:
      tags:
      - inference
      summary: 'Metric depth of a rectified pair: Z = fx * baseline / (d + doffs)'
      operationId: depth_v1_depth_post
      parameters:
      - name: X-Request-Timeout-Ms
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          description: Shortens the request deadline (milliseconds)
          title: X-Request-Timeout-Ms
        description: Shortens the request deadline (milliseconds)
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              $ref: '#/components/schemas/Body_depth_v1_depth_post'
      responses:
        '200':
          description: 'png16: uint16, value = disparity x 256 (KITTI), 0 = invalid. npy: float32 H x
            W pixels, NaN = invalid. npz: float32 arrays disparity, confidence (where the model has it)
            and, on /v1/depth, depth. color: 8-bit RGB PNG, turbo colour map, black = invalid.'
          content:
            image/png:
              schema:
                type: string
                format: binary
            application/x-npy:
              schema:
                type: string
                format: binary
            application/x-npz:
              schema:
                type: string
                format: binary
          headers:
            Server-Timing:
              schema:
                type: string
            X-Request-ID:
              schema:
                type: string
            X-Model-Name:
              schema:
                type: string
            X-Model-Version:
              schema:
                type: string
            X-Quality:
              schema:
                type: string
                enum:
                - fast
                - balanced
                - best
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid-image
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unknown-model
        '406':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not-acceptable
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: payload-too-large / image-too-large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported-media-type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing-field / invalid-parameter / unknown-field / shape-mismatch / confidence-unavailable
            / quality-unavailable
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not-ready / queue-full
        '504':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: deadline-exceeded
  /v1/pointcloud:
    post:
      tags:
      - inference
      summary: 3D points of a rectified pair (binary PLY, metres, left camera frame)
      operationId: pointcloud_v1_pointcloud_post
      parameters:
      - name: X-Request-Timeout-Ms
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          description: Shortens the request deadline (milliseconds)
          title: X-Request-Timeout-Ms
        description: Shortens the request deadline (milliseconds)
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              $ref: '#/components/schemas/Body_pointcloud_v1_pointcloud_post'
      responses:
        '200':
          description: 'Binary little-endian PLY: float x, y, z in metres, uchar red, green, blue from
            the left image'
          content:
            application/x-ply:
              schema:
                type: string
                format: binary
          headers:
            Server-Timing:
              schema:
                type: string
            X-Request-ID:
              schema:
                type: string
            X-Model-Name:
              schema:
                type: string
            X-Model-Version:
              schema:
                type: string
            X-Quality:
              schema:
                type: string
                enum:
                - fast
                - balanced
                - best
            X-Point-Count:
              schema:
                type: integer
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid-image
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unknown-model
        '406':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not-acceptable
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: payload-too-large / image-too-large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported-media-type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing-field / invalid-parameter / unknown-field / shape-mismatch / confidence-unavailable
            / quality-unavailable
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not-ready / queue-full
        '504':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: deadline-exceeded
  /v1/rigs:
    get:
      tags:
      - rigs
      summary: The camera rigs loaded at startup (DBSTEREO_RIGS_DIR)
      operationId: list_rigs_v1_rigs_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                additionalProperties: true
                type: object
                title: Response List Rigs V1 Rigs Get
  /v1/rigs/{name}:
    get:
      tags:
      - rigs
      summary: A rig's calibration and its rectified cameras (P1, P2, Q, size)
      operationId: get_rig_v1_rigs__name__get
      parameters:
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                type: object
                additionalProperties: true
                title: Response Get Rig V1 Rigs  Name  Get
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Not Found
        '422':
          description: Validation Error
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/HTTPValidationError'
  /v1/rectify:
    post:
      tags:
      - rigs
      summary: Rectify a raw pair with a rig's calibration (no model runs)
      operationId: rectify_v1_rectify_post
      parameters:
      - name: X-Request-Timeout-Ms
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          description: Shortens the request deadline (milliseconds)
          title: X-Request-Timeout-Ms
        description: Shortens the request deadline (milliseconds)
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              $ref: '#/components/schemas/Body_rectify_v1_rectify_post'
      responses:
        '200':
          description: 'The rectified pair: NPZ (Accept: application/x-npz; left, right uint8, Q, P1,
            P2) or a side-by-side PNG with horizontal guide lines (for a person)'
          content:
            application/x-npz:
              schema:
                type: string
                format: binary
            image/png:
              schema:
                type: string
                format: binary
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Bad Request
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Not Found
        '406':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Not Acceptable
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Request Entity Too Large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Unsupported Media Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Unprocessable Entity
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Service Unavailable
        '504':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Gateway Timeout
  /v1/models:
    get:
      tags:
      - models
      summary: Loaded models, their providers and model cards
      operationId: list_models_v1_models_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                additionalProperties: true
                type: object
                title: Response List Models V1 Models Get
  /healthz:
    get:
      tags:
      - health
      summary: 'Liveness: the process and its event loop answer'
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                additionalProperties: true
                type: object
                title: Response Healthz Healthz Get
  /readyz:
    get:
      tags:
      - health
      summary: 'Readiness: default model loaded and warm, not draining'
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        '503':
          description: Service Unavailable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v2/health/live:
    get:
      tags:
      - open-inference-protocol
      summary: Oip Live
      operationId: oip_live_v2_health_live_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                additionalProperties: true
                type: object
                title: Response Oip Live V2 Health Live Get
  /v2/health/ready:
    get:
      tags:
      - open-inference-protocol
      summary: Oip Ready
      operationId: oip_ready_v2_health_ready_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        '503':
          description: Service Unavailable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v2/models/{name}:
    get:
      tags:
      - open-inference-protocol
      summary: Oip Model
      operationId: oip_model_v2_models__name__get
      parameters:
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                type: object
                additionalProperties: true
                title: Response Oip Model V2 Models  Name  Get
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Not Found
        '422':
          description: Validation Error
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/HTTPValidationError'
  /v2/models/{name}/ready:
    get:
      tags:
      - open-inference-protocol
      summary: Oip Model Ready
      operationId: oip_model_ready_v2_models__name__ready_get
      parameters:
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Not Found
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Service Unavailable
        '422':
          description: Validation Error
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/HTTPValidationError'
  /v2/models/{name}/infer:
    post:
      tags:
      - open-inference-protocol
      summary: Open Inference Protocol inference (JSON or binary tensors)
      operationId: oip_infer_v2_models__name__infer_post
      parameters:
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      - name: X-Request-Timeout-Ms
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: X-Request-Timeout-Ms
      responses:
        '200':
          description: Outputs 'disparity' (pixels) and 'confidence' ([0, 1]), FP32 [H, W]; binary ones
            follow the JSON header (Inference-Header-Content-Length)
          content:
            application/json:
              schema:
                type: object
            application/octet-stream:
              schema:
                type: string
                format: binary
        '400':
          content:
            application/json:
              schema:
                type: object
                required:
                - error
                properties:
                  error:
                    type: string
          description: bad request
        '404':
          content:
            application/json:
              schema:
                type: object
                required:
                - error
                properties:
                  error:
                    type: string
          description: unknown model
        '413':
          content:
            application/json:
              schema:
                type: object
                required:
                - error
                properties:
                  error:
                    type: string
          description: too large
        '503':
          content:
            application/json:
              schema:
                type: object
                required:
                - error
                properties:
                  error:
                    type: string
          description: not ready / queue full
        '504':
          content:
            application/json:
              schema:
                type: object
                required:
                - error
                properties:
                  error:
                    type: string
          description: deadline exceeded
        '422':
          description: Validation Error
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/HTTPValidationError'
      requestBody:
        required: true
        description: 'Inputs ''left'' and ''right'', UINT8, shape [H, W, 3] (RGB) or [H, W]. JSON, or
          with Inference-Header-Content-Length: that many bytes of JSON followed by the binary tensors.'
        content:
          application/json:
            schema:
              type: object
              required:
              - inputs
              properties:
                id:
                  type: string
                inputs:
                  type: array
                  items:
                    type: object
                    required:
                    - name
                    - shape
                    - datatype
                    properties:
                      name:
                        type: string
                        enum:
                        - left
                        - right
                      shape:
                        type: array
                        items:
                          type: integer
                      datatype:
                        type: string
                        enum:
                        - UINT8
                      data:
                        type: array
                      parameters:
                        type: object
                        properties:
                          binary_data_size:
                            type: integer
                  minItems: 2
                  maxItems: 2
                outputs:
                  type: array
                  items:
                    type: object
                    properties:
                      name:
                        type: string
                        enum:
                        - disparity
                        - confidence
                      parameters:
                        type: object
                        properties:
                          binary_data:
                            type: boolean
                parameters:
                  type: object
                  properties:
                    binary_data_output:
                      type: boolean
                    quality:
                      type: string
                      enum:
                      - fast
                      - balanced
                      - best
          application/octet-stream:
            schema:
              type: string
              format: binary
  /metrics:
    get:
      tags:
      - health
      summary: Prometheus metrics
      operationId: prometheus_metrics_get
      responses:
        '200':
          description: Successful Response
          content:
            text/plain:
              schema:
                type: string
  /problems/{slug}:
    get:
      tags:
      - errors
      summary: What a problem type means
      operationId: problem_doc_problems__slug__get
      parameters:
      - name: slug
        in: path
        required: true
        schema:
          type: string
          title: Slug
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                type: object
                additionalProperties: true
                title: Response Problem Doc Problems  Slug  Get
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Not Found
        '422':
          description: Validation Error
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/HTTPValidationError'
  /:
    get:
      tags:
      - page
      summary: The evaluation page
      operationId: page__get
      responses:
        '200':
          description: HTML page
          content:
            text/html: {}
  /static/{name}:
    get:
      tags:
      - page
      summary: The page's sample pair
      operationId: static_static__name__get
      parameters:
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      responses:
        '200':
          description: PNG
          content:
            image/png: {}
        '404':
          description: not-found
        '422':
          description: Validation Error
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/HTTPValidationError'
components:
  schemas:
    Body_depth_v1_depth_post:
      properties:
        left:
          type: string
          format: binary
          contentMediaType: application/octet-stream
          title: Left
          description: Left image
        right:
          type: string
          format: binary
          contentMediaType: application/octet-stream
          title: Right
          description: Right image, same size
        fx:
          anyOf:
          - type: number
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Fx
          description: Focal length in pixels (at the input size)
        baseline:
          anyOf:
          - type: number
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Baseline
          description: Baseline in metres
        doffs:
          type: number
          title: Doffs
          description: x-difference of principal points (px)
          default: 0.0
        model:
          anyOf:
          - type: string
          - type: 'null'
          title: Model
          description: Model name; the default model if omitted
        format:
          anyOf:
          - type: string
            enum:
            - png16
            - npy
            - npz
          - type: 'null'
          title: Format
          description: Response format; overrides Accept
        max_side:
          anyOf:
          - type: integer
            minimum: 32.0
          - type: 'null'
          title: Max Side
          description: Downsample so the longer side is at most this; the result comes back at the input
            resolution
        scale:
          anyOf:
          - type: number
            maximum: 1.0
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Scale
          description: Downsample by this factor (0 < scale <= 1)
        min_confidence:
          anyOf:
          - type: number
            maximum: 1.0
            minimum: 0.0
          - type: 'null'
          title: Min Confidence
          description: Pixels whose confidence is below this are invalid (0 in PNG, NaN in NPY/NPZ, left
            out of point clouds)
        rig:
          anyOf:
          - type: string
          - type: 'null'
          title: Rig
          description: 'A rig loaded at startup (GET /v1/rigs): the pair is raw, rectified with its calibration;
            answers in the rectified left frame'
        calibration:
          anyOf:
          - type: string
          - type: 'null'
          title: Calibration
          description: 'A rig''s calibration, inline (JSON: image_size, left/right K and D, R, T, units);
            as rig, without a name'
        quality:
          anyOf:
          - type: string
            enum:
            - fast
            - balanced
            - best
          - type: 'null'
          title: Quality
          description: Quality profile (GET /v1/models lists each model's, with its measured time and
            accuracy); default DBSTEREO_DEFAULT_QUALITY, balanced
      type: object
      required:
      - left
      - right
      title: Body_depth_v1_depth_post
    Body_disparity_v1_disparity_post:
      properties:
        left:
          type: string
          format: binary
          contentMediaType: application/octet-stream
          title: Left
          description: Left image
        right:
          type: string
          format: binary
          contentMediaType: application/octet-stream
          title: Right
          description: Right image, same size
        model:
          anyOf:
          - type: string
          - type: 'null'
          title: Model
          description: Model name; the default model if omitted
        format:
          anyOf:
          - type: string
            enum:
            - png16
            - npy
            - npz
            - color
          - type: 'null'
          title: Format
          description: 'Response format; overrides Accept (color: only by this field)'
        max_side:
          anyOf:
          - type: integer
            minimum: 32.0
          - type: 'null'
          title: Max Side
          description: Downsample so the longer side is at most this; the result comes back at the input
            resolution
        scale:
          anyOf:
          - type: number
            maximum: 1.0
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Scale
          description: Downsample by this factor (0 < scale <= 1)
        min_confidence:
          anyOf:
          - type: number
            maximum: 1.0
            minimum: 0.0
          - type: 'null'
          title: Min Confidence
          description: Pixels whose confidence is below this are invalid (0 in PNG, NaN in NPY/NPZ, left
            out of point clouds)
        color_min:
          anyOf:
          - type: number
          - type: 'null'
          title: Color Min
          description: 'format=color: disparity shown darkest (default 0)'
        color_max:
          anyOf:
          - type: number
          - type: 'null'
          title: Color Max
          description: 'format=color: disparity shown brightest (default the model''s range)'
        rig:
          anyOf:
          - type: string
          - type: 'null'
          title: Rig
          description: 'A rig loaded at startup (GET /v1/rigs): the pair is raw, rectified with its calibration;
            answers in the rectified left frame'
        calibration:
          anyOf:
          - type: string
          - type: 'null'
          title: Calibration
          description: 'A rig''s calibration, inline (JSON: image_size, left/right K and D, R, T, units);
            as rig, without a name'
        quality:
          anyOf:
          - type: string
            enum:
            - fast
            - balanced
            - best
          - type: 'null'
          title: Quality
          description: Quality profile (GET /v1/models lists each model's, with its measured time and
            accuracy); default DBSTEREO_DEFAULT_QUALITY, balanced
      type: object
      required:
      - left
      - right
      title: Body_disparity_v1_disparity_post
    Body_pointcloud_v1_pointcloud_post:
      properties:
        left:
          type: string
          format: binary
          contentMediaType: application/octet-stream
          title: Left
          description: Left image
        right:
          type: string
          format: binary
          contentMediaType: application/octet-stream
          title: Right
          description: Right image, same size
        fx:
          anyOf:
          - type: number
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Fx
          description: Focal length x (px); with cx, cy, baseline, or give Q
        fy:
          anyOf:
          - type: number
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Fy
          description: Focal length y (px); default fx
        cx:
          anyOf:
          - type: number
          - type: 'null'
          title: Cx
          description: Principal point x (px)
        cy:
          anyOf:
          - type: number
          - type: 'null'
          title: Cy
          description: Principal point y (px)
        baseline:
          anyOf:
          - type: number
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Baseline
          description: Baseline in metres
        doffs:
          type: number
          title: Doffs
          description: x-difference of principal points (px)
          default: 0.0
        Q:
          anyOf:
          - type: string
          - type: 'null'
          title: Q
          description: OpenCV's 4x4 reprojection matrix, 16 numbers row-major; replaces fx, fy, cx, cy,
            baseline
        stride:
          type: integer
          maximum: 64.0
          minimum: 1.0
          title: Stride
          description: Keep every stride-th row and column
          default: 1
        model:
          anyOf:
          - type: string
          - type: 'null'
          title: Model
          description: Model name; the default model if omitted
        max_side:
          anyOf:
          - type: integer
            minimum: 32.0
          - type: 'null'
          title: Max Side
          description: Downsample so the longer side is at most this; the result comes back at the input
            resolution
        scale:
          anyOf:
          - type: number
            maximum: 1.0
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Scale
          description: Downsample by this factor (0 < scale <= 1)
        min_confidence:
          anyOf:
          - type: number
            maximum: 1.0
            minimum: 0.0
          - type: 'null'
          title: Min Confidence
          description: Pixels whose confidence is below this are invalid (0 in PNG, NaN in NPY/NPZ, left
            out of point clouds)
        rig:
          anyOf:
          - type: string
          - type: 'null'
          title: Rig
          description: 'A rig loaded at startup (GET /v1/rigs): the pair is raw, rectified with its calibration;
            answers in the rectified left frame'
        calibration:
          anyOf:
          - type: string
          - type: 'null'
          title: Calibration
          description: 'A rig''s calibration, inline (JSON: image_size, left/right K and D, R, T, units);
            as rig, without a name'
        quality:
          anyOf:
          - type: string
            enum:
            - fast
            - balanced
            - best
          - type: 'null'
          title: Quality
          description: Quality profile (GET /v1/models lists each model's, with its measured time and
            accuracy); default DBSTEREO_DEFAULT_QUALITY, balanced
      type: object
      required:
      - left
      - right
      title: Body_pointcloud_v1_pointcloud_post
    Body_rectify_v1_rectify_post:
      properties:
        left:
          type: string
          format: binary
          contentMediaType: application/octet-stream
          title: Left
          description: Raw left image
        right:
          type: string
          format: binary
          contentMediaType: application/octet-stream
          title: Right
          description: Raw right image, same size
        rig:
          anyOf:
          - type: string
          - type: 'null'
          title: Rig
          description: 'A rig loaded at startup (GET /v1/rigs): the pair is raw, rectified with its calibration;
            answers in the rectified left frame'
        calibration:
          anyOf:
          - type: string
          - type: 'null'
          title: Calibration
          description: 'A rig''s calibration, inline (JSON: image_size, left/right K and D, R, T, units);
            as rig, without a name'
        format:
          anyOf:
          - type: string
          - type: 'null'
          title: Format
          description: npz or png; overrides Accept
      type: object
      required:
      - left
      - right
      title: Body_rectify_v1_rectify_post
    HTTPValidationError:
      properties:
        detail:
          items:
            $ref: '#/components/schemas/ValidationError'
          type: array
          title: Detail
      type: object
      title: HTTPValidationError
    ValidationError:
      properties:
        loc:
          items:
            anyOf:
            - type: string
            - type: integer
          type: array
          title: Location
        msg:
          type: string
          title: Message
        type:
          type: string
          title: Error Type
        input:
          title: Input
        ctx:
          type: object
          title: Context
      type: object
      required:
      - loc
      - msg
      - type
      title: ValidationError
    Problem:
      type: object
      description: RFC 9457 problem details
      required:
      - type
      - title
      - status
      properties:
        type:
          type: string
          enum:
          - /problems/bad-request
          - /problems/invalid-image
          - /problems/invalid-frame
          - /problems/unauthorized
          - /problems/forbidden
          - /problems/not-found
          - /problems/unknown-model
          - /problems/unknown-rig
          - /problems/method-not-allowed
          - /problems/not-acceptable
          - /problems/request-timeout
          - /problems/payload-too-large
          - /problems/image-too-large
          - /problems/unsupported-media-type
          - /problems/missing-field
          - /problems/invalid-parameter
          - /problems/unknown-field
          - /problems/shape-mismatch
          - /problems/image-too-small
          - /problems/invalid-calibration
          - /problems/calibration-mismatch
          - /problems/confidence-unavailable
          - /problems/quality-unavailable
          - /problems/too-many-requests
          - /problems/internal-error
          - /problems/not-ready
          - /problems/queue-full
          - /problems/deadline-exceeded
        title:
          type: string
        status:
          type: integer
        detail:
          type: string
        instance:
          type: string
