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
          description: 'PNG: uint16, value = disparity x 256 (KITTI), 0 = invalid. NPY: float32 H x W
            pixels.'
          content:
            image/png:
              schema:
                type: string
                format: binary
            application/x-npy:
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
          description: missing-field / invalid-parameter / shape-mismatch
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
          description: 'PNG: uint16, value = disparity x 256 (KITTI), 0 = invalid. NPY: float32 H x W
            pixels.'
          content:
            image/png:
              schema:
                type: string
                format: binary
            application/x-npy:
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
          description: missing-field / invalid-parameter / shape-mismatch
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
          type: number
          exclusiveMinimum: 0.0
          title: Fx
          description: Focal length in pixels (at the input size)
        baseline:
          type: number
          exclusiveMinimum: 0.0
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
      type: object
      required:
      - left
      - right
      - fx
      - baseline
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
      type: object
      required:
      - left
      - right
      title: Body_disparity_v1_disparity_post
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
          - /problems/invalid-image
          - /problems/not-found
          - /problems/unknown-model
          - /problems/method-not-allowed
          - /problems/not-acceptable
          - /problems/request-timeout
          - /problems/payload-too-large
          - /problems/image-too-large
          - /problems/unsupported-media-type
          - /problems/missing-field
          - /problems/invalid-parameter
          - /problems/shape-mismatch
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
