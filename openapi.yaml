openapi: 3.1.0
info:
  title: Cas6D pose service
  description: Few-shot 6DoF object pose estimation. Upload a support set of posed RGB photos of an object,
    then post query photos to get the object -> camera pose in the object's units. Errors are RFC 9457
    problem documents (application/problem+json).
  version: 0.1.0
paths:
  /objects:
    post:
      tags:
      - objects
      summary: Upload a support set
      operationId: create_object_objects_post
      security:
      - APIKeyHeader: []
      parameters:
      - name: replace
        in: query
        required: false
        schema:
          type: boolean
          description: replace an existing id
          default: false
          title: Replace
        description: replace an existing id
      responses:
        '201':
          description: stored
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectInfo'
          headers:
            Location:
              description: URL of the object
              schema:
                type: string
        '200':
          description: replaced (replace=true)
          headers:
            Location:
              description: URL of the object
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectInfo'
        '202':
          description: 'accepted without poses: a build job estimates them; GET Location shows its status
            (building, ready, failed)'
          headers:
            Location:
              description: URL of the object
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectInfo'
        '400':
          description: malformed request (multipart, JSON, missing or unexpected parts)
          content: &id001
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: missing or invalid X-API-Key
          content: *id001
        '409':
          description: 'the id exists (use PUT or ?replace=true); for a pose query or a preview: the object
            is not ready (building or failed)'
          content: *id001
        '413':
          description: request body over the configured limit
          content: *id001
        '415':
          description: not multipart/form-data
          content: *id001
        '422':
          description: invalid content (manifest, K, poses, images, views)
          content: *id001
        '503':
          description: work queue full or store unreachable (see Retry-After), or estimator unavailable
          content: *id001
          headers:
            Retry-After:
              description: seconds to wait
              schema:
                type: integer
      requestBody:
        required: true
        description: 'Either `manifest` (JSON) plus one `images` file part per view (matched to `views[].image`
          by filename), or one `archive` part: a zip of a support-set folder (manifest.json + images).'
        content:
          multipart/form-data:
            schema:
              type: object
              properties:
                manifest:
                  $ref: '#/components/schemas/Manifest'
                images:
                  type: array
                  items:
                    type: string
                    format: binary
                  minItems: 1
                archive:
                  type: string
                  format: binary
              anyOf:
              - required:
                - manifest
                - images
              - required:
                - archive
            encoding:
              manifest:
                contentType: application/json
              images:
                contentType: image/png, image/jpeg
              archive:
                contentType: application/zip
    get:
      tags:
      - objects
      summary: List objects
      operationId: list_objects_objects_get
      security:
      - APIKeyHeader: []
      parameters:
      - name: limit
        in: query
        required: false
        schema:
          type: integer
          maximum: 1000
          minimum: 1
          default: 100
          title: Limit
      - name: offset
        in: query
        required: false
        schema:
          type: integer
          maximum: 1000000000
          minimum: 0
          default: 0
          title: Offset
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectList'
        '401':
          description: missing or invalid X-API-Key
          content: *id001
        '422':
          description: invalid content (manifest, K, poses, images, views)
          content: *id001
        '503':
          description: work queue full or store unreachable (see Retry-After), or estimator unavailable
          content: *id001
          headers:
            Retry-After:
              description: seconds to wait
              schema:
                type: integer
  /objects/{object_id}:
    put:
      tags:
      - objects
      summary: Create or replace a support set
      operationId: put_object_objects__object_id__put
      security:
      - APIKeyHeader: []
      parameters:
      - name: object_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$
          description: object id
          examples:
          - ape
          title: Object Id
        description: object id
      responses:
        '201':
          description: created
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectInfo'
          headers:
            Location:
              description: URL of the object
              schema:
                type: string
        '200':
          description: replaced
          headers:
            Location:
              description: URL of the object
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectInfo'
        '202':
          description: 'accepted without poses: a build job estimates them; GET Location shows its status
            (building, ready, failed)'
          headers:
            Location:
              description: URL of the object
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectInfo'
        '400':
          description: malformed request (multipart, JSON, missing or unexpected parts)
          content: *id001
        '401':
          description: missing or invalid X-API-Key
          content: *id001
        '413':
          description: request body over the configured limit
          content: *id001
        '415':
          description: not multipart/form-data
          content: *id001
        '422':
          description: invalid content (manifest, K, poses, images, views)
          content: *id001
        '503':
          description: work queue full or store unreachable (see Retry-After), or estimator unavailable
          content: *id001
          headers:
            Retry-After:
              description: seconds to wait
              schema:
                type: integer
      requestBody:
        required: true
        description: 'Either `manifest` (JSON) plus one `images` file part per view (matched to `views[].image`
          by filename), or one `archive` part: a zip of a support-set folder (manifest.json + images).'
        content:
          multipart/form-data:
            schema:
              type: object
              properties:
                manifest:
                  $ref: '#/components/schemas/Manifest'
                images:
                  type: array
                  items:
                    type: string
                    format: binary
                  minItems: 1
                archive:
                  type: string
                  format: binary
              anyOf:
              - required:
                - manifest
                - images
              - required:
                - archive
            encoding:
              manifest:
                contentType: application/json
              images:
                contentType: image/png, image/jpeg
              archive:
                contentType: application/zip
    get:
      tags:
      - objects
      summary: Object metadata
      operationId: get_object_objects__object_id__get
      security:
      - APIKeyHeader: []
      parameters:
      - name: object_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$
          description: object id
          examples:
          - ape
          title: Object Id
        description: object id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectInfo'
        '401':
          description: missing or invalid X-API-Key
          content: *id001
        '404':
          description: unknown object
          content: *id001
        '422':
          description: invalid content (manifest, K, poses, images, views)
          content: *id001
        '503':
          description: work queue full or store unreachable (see Retry-After), or estimator unavailable
          content: *id001
          headers:
            Retry-After:
              description: seconds to wait
              schema:
                type: integer
    delete:
      tags:
      - objects
      summary: Delete an object
      operationId: delete_object_objects__object_id__delete
      security:
      - APIKeyHeader: []
      parameters:
      - name: object_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$
          description: object id
          examples:
          - ape
          title: Object Id
        description: object id
      responses:
        '204':
          description: deleted
        '401':
          description: missing or invalid X-API-Key
          content: *id001
        '404':
          description: unknown object
          content: *id001
        '422':
          description: invalid content (manifest, K, poses, images, views)
          content: *id001
        '503':
          description: work queue full or store unreachable (see Retry-After), or estimator unavailable
          content: *id001
          headers:
            Retry-After:
              description: seconds to wait
              schema:
                type: integer
  /objects/{object_id}/manifest:
    get:
      tags:
      - objects
      summary: The stored manifest
      description: 'The manifest the object is served from: for an object built from photos without poses,
        the estimated poses, intrinsics, units and extent (upload it again as is to reuse them); while
        building or after a failed build, the upload as it came.'
      operationId: get_manifest_objects__object_id__manifest_get
      security:
      - APIKeyHeader: []
      parameters:
      - name: object_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$
          description: object id
          examples:
          - ape
          title: Object Id
        description: object id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Manifest'
        '401':
          description: missing or invalid X-API-Key
          content: *id001
        '404':
          description: unknown object
          content: *id001
        '422':
          description: invalid content (manifest, K, poses, images, views)
          content: *id001
        '503':
          description: work queue full or store unreachable (see Retry-After), or estimator unavailable
          content: *id001
          headers:
            Retry-After:
              description: seconds to wait
              schema:
                type: integer
  /objects/{object_id}/preview.png:
    get:
      tags:
      - objects
      summary: Support photos with the extent drawn
      description: 'A PNG grid of up to `views` support photos (farthest-point order), each with the object''s
        extent box and axes (x red, y green, z blue) drawn at its pose: a check of estimated poses and
        extent.'
      operationId: get_preview_objects__object_id__preview_png_get
      security:
      - APIKeyHeader: []
      parameters:
      - name: object_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$
          description: object id
          examples:
          - ape
          title: Object Id
        description: object id
      - name: views
        in: query
        required: false
        schema:
          type: integer
          maximum: 64
          minimum: 1
          description: photos shown
          default: 12
          title: Views
        description: photos shown
      - name: tile
        in: query
        required: false
        schema:
          type: integer
          maximum: 1024
          minimum: 64
          description: tile width, px
          default: 320
          title: Tile
        description: tile width, px
      responses:
        '200':
          description: the gallery
          content:
            image/png:
              schema:
                type: string
                format: binary
        '401':
          description: missing or invalid X-API-Key
          content: *id001
        '404':
          description: unknown object
          content: *id001
        '409':
          description: 'the id exists (use PUT or ?replace=true); for a pose query or a preview: the object
            is not ready (building or failed)'
          content: *id001
        '422':
          description: invalid content (manifest, K, poses, images, views)
          content: *id001
        '503':
          description: work queue full or store unreachable (see Retry-After), or estimator unavailable
          content: *id001
          headers:
            Retry-After:
              description: seconds to wait
              schema:
                type: integer
  /objects/{object_id}/pose:
    post:
      tags:
      - pose
      summary: Estimate the object's pose
      operationId: estimate_pose_objects__object_id__pose_post
      security:
      - APIKeyHeader: []
      parameters:
      - name: object_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$
          description: object id
          examples:
          - ape
          title: Object Id
        description: object id
      responses:
        '200':
          description: 'the pose (found=false: not found). With `Accept: image/png` the overlay PNG instead
            (pose in X-Cas6D-* headers)'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/PoseResult'
            image/png:
              schema:
                type: string
                format: binary
        '400':
          description: malformed request (multipart, JSON, missing or unexpected parts)
          content: *id001
        '401':
          description: missing or invalid X-API-Key
          content: *id001
        '404':
          description: unknown object
          content: *id001
        '409':
          description: 'the id exists (use PUT or ?replace=true); for a pose query or a preview: the object
            is not ready (building or failed)'
          content: *id001
        '413':
          description: request body over the configured limit
          content: *id001
        '415':
          description: not multipart/form-data
          content: *id001
        '422':
          description: invalid content (manifest, K, poses, images, views)
          content: *id001
        '503':
          description: work queue full or store unreachable (see Retry-After), or estimator unavailable
          content: *id001
          headers:
            Retry-After:
              description: seconds to wait
              schema:
                type: integer
      requestBody:
        required: true
        description: '`image` (PNG/JPEG file), `camera` (JSON {K}), optional `options` (JSON).'
        content:
          multipart/form-data:
            schema:
              type: object
              required:
              - image
              - camera
              properties:
                image:
                  type: string
                  format: binary
                camera:
                  $ref: '#/components/schemas/Camera'
                options:
                  $ref: '#/components/schemas/PoseOptions'
            encoding:
              image:
                contentType: image/png, image/jpeg
              camera:
                contentType: application/json
              options:
                contentType: application/json
  /boards/{spec}.png:
    get:
      tags:
      - boards
      summary: A printable ChArUco board
      description: 'The board `{squares_x}x{squares_y}-{square}-{marker}-{dictionary}` (e.g. `7x5-30-22-DICT_5X5_100`)
        with a white margin of one square. With `square` and `marker` in millimetres, printed at `dpi`
        (no scaling) the squares have the stated size: measure one after printing and put the measured
        lengths in the manifest''s `board` (units mm).'
      operationId: board_png_boards__spec__png_get
      security:
      - APIKeyHeader: []
      parameters:
      - name: spec
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^(\d{1,2})x(\d{1,2})-(\d+(?:\.\d+)?)-(\d+(?:\.\d+)?)-(DICT_[A-Z0-9_]+)$
          examples:
          - 7x5-30-22-DICT_5X5_100
          title: Spec
      - name: dpi
        in: query
        required: false
        schema:
          type: integer
          maximum: 1200
          minimum: 50
          description: print resolution
          default: 300
          title: Dpi
        description: print resolution
      responses:
        '200':
          description: the board, greyscale PNG
          content:
            image/png:
              schema:
                type: string
                format: binary
        '401':
          description: missing or invalid X-API-Key
          content: *id001
        '422':
          description: invalid content (manifest, K, poses, images, views)
          content: *id001
        '503':
          description: work queue full or store unreachable (see Retry-After), or estimator unavailable
          content: *id001
          headers:
            Retry-After:
              description: seconds to wait
              schema:
                type: integer
  /healthz:
    get:
      tags:
      - operations
      summary: Liveness
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
  /readyz:
    get:
      tags:
      - operations
      summary: 'Readiness: estimator loaded, store writable'
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Ready'
        '503':
          description: not ready
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Ready'
  /metrics:
    get:
      tags:
      - operations
      summary: Prometheus metrics
      operationId: metrics_metrics_get
      responses:
        '200':
          description: Prometheus text exposition 0.0.4
          content:
            text/plain:
              schema:
                type: string
        '401':
          description: missing or invalid X-API-Key
          content: *id001
      security:
      - APIKeyHeader: []
  /version:
    get:
      tags:
      - operations
      summary: Service, estimator and model versions
      operationId: version_version_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/VersionInfo'
        '401':
          description: missing or invalid X-API-Key
          content: *id001
      security:
      - APIKeyHeader: []
components:
  schemas:
    BoardSpec:
      properties:
        squares_x:
          type: integer
          maximum: 64.0
          minimum: 3.0
          title: Squares X
          description: squares along the board's width
        squares_y:
          type: integer
          maximum: 64.0
          minimum: 3.0
          title: Squares Y
          description: squares along the board's height
        square:
          type: number
          exclusiveMinimum: 0.0
          title: Square
          description: side of a square, units
        marker:
          type: number
          exclusiveMinimum: 0.0
          title: Marker
          description: side of a marker, units
        dictionary:
          type: string
          title: Dictionary
          description: OpenCV ArUco dictionary name
          default: DICT_5X5_100
      additionalProperties: false
      type: object
      required:
      - squares_x
      - squares_y
      - square
      - marker
      title: BoardSpec
      description: 'A ChArUco board: `squares_x` x `squares_y` squares of side `square`, with ArUco

        markers of side `marker` from `dictionary` in the white squares (lengths in the

        manifest''s units, as printed).'
    BuildInfo:
      properties:
        method:
          type: string
          title: Method
          description: '''sfm'' (structure from motion) or ''board'' (ChArUco)'
        stage:
          type: string
          title: Stage
          description: queued, the step running, done or failed
        progress:
          type: number
          maximum: 1.0
          minimum: 0.0
          title: Progress
          description: share of the build done (by stage)
        reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Reason
          description: why the build failed
        views:
          type: integer
          title: Views
          description: views uploaded
        registered_views:
          anyOf:
          - type: integer
          - type: 'null'
          title: Registered Views
          description: views that got a pose
        unregistered_views:
          items:
            type: string
          type: array
          title: Unregistered Views
          description: views[].image of the views without a pose (left out of the object)
          default: []
        extent_estimated:
          anyOf:
          - type: boolean
          - type: 'null'
          title: Extent Estimated
          description: the extent was estimated from the reconstructed points
        queued_at:
          anyOf:
          - type: string
          - type: 'null'
          title: Queued At
        started_at:
          anyOf:
          - type: string
          - type: 'null'
          title: Started At
        finished_at:
          anyOf:
          - type: string
          - type: 'null'
          title: Finished At
        build_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Build S
          description: seconds the build took
        attempts:
          type: integer
          title: Attempts
          description: times the build started (a restart starts it again)
          default: 0
        board_rms_px_median:
          anyOf:
          - type: number
          - type: 'null'
          title: Board Rms Px Median
          description: 'board builds: median reprojection error of the board''s corners'
      type: object
      required:
      - method
      - stage
      - progress
      - views
      title: BuildInfo
      description: The build job of an upload without poses (`service.onboarding`).
    CandidateOut:
      properties:
        pose:
          $ref: '#/components/schemas/Pose'
        score:
          type: number
          title: Score
        view_index:
          anyOf:
          - type: integer
          - type: 'null'
          title: View Index
          description: support view the candidate started from
      type: object
      required:
      - pose
      - score
      title: CandidateOut
    Extent:
      properties:
        center:
          anyOf:
          - items:
              type: number
            type: array
            maxItems: 3
            minItems: 3
          - type: 'null'
          title: Center
        size:
          anyOf:
          - items:
              type: number
            type: array
            maxItems: 3
            minItems: 3
          - type: 'null'
          title: Size
        points:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
            minItems: 1
          - type: 'null'
          title: Points
      additionalProperties: false
      type: object
      title: Extent
    ExtentInfo:
      properties:
        center:
          items:
            type: number
          type: array
          title: Center
          description: box centre, object frame, user units
        size:
          items:
            type: number
          type: array
          title: Size
          description: box size (x, y, z), user units
        diameter:
          type: number
          title: Diameter
          description: diameter of the sphere around the box (user units)
        from_points:
          type: boolean
          title: From Points
          description: derived from an uploaded point cloud
          default: false
      type: object
      required:
      - center
      - size
      - diameter
      title: ExtentInfo
    Health:
      properties:
        status:
          type: string
          const: ok
          title: Status
          default: ok
      type: object
      title: Health
    Manifest:
      additionalProperties: false
      properties:
        id:
          pattern: ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$
          title: Id
          type: string
        extent:
          anyOf:
          - $ref: '#/components/schemas/Extent'
          - type: 'null'
          default: null
          description: required with poses; an unposed upload may leave it out (estimated)
        units:
          default: mm
          description: units of poses, extent, scale and board; an unposed upload with neither scale nor
            board is stored in units 'sfm'
          maxLength: 16
          minLength: 1
          title: Units
          type: string
        up:
          anyOf:
          - items:
              type: number
            maxItems: 3
            minItems: 3
            type: array
          - type: 'null'
          default: null
          title: Up
        scale:
          anyOf:
          - $ref: '#/components/schemas/ScaleSpec'
          - type: 'null'
          default: null
          description: 'unposed uploads: one known distance'
        board:
          anyOf:
          - $ref: '#/components/schemas/BoardSpec'
          - type: 'null'
          default: null
          description: 'unposed uploads: the printed ChArUco board in every photo; poses come from it,
            in the board''s frame and `units`'
        refine_focal:
          default: false
          description: 'unposed uploads: let the reconstruction refine each view''s focal length'
          title: Refine Focal
          type: boolean
        views:
          items:
            $ref: '#/components/schemas/ViewSpec'
          minItems: 4
          title: Views
          type: array
      required:
      - id
      - views
      title: Manifest
      type: object
    ObjectInfo:
      properties:
        id:
          type: string
          title: Id
        status:
          type: string
          enum:
          - building
          - ready
          - failed
          title: Status
          description: 'ready: posed and prepared (pose queries answered); building: a build job is estimating
            the poses (see build); failed: the build stopped (build.reason)'
          default: ready
        build:
          anyOf:
          - $ref: '#/components/schemas/BuildInfo'
          - type: 'null'
          description: uploads without poses only
        num_views:
          type: integer
          title: Num Views
        units:
          type: string
          title: Units
        extent:
          anyOf:
          - $ref: '#/components/schemas/ExtentInfo'
          - type: 'null'
          description: null until the object is ready
        up:
          anyOf:
          - items:
              type: number
            type: array
          - type: 'null'
          title: Up
          description: object-frame up axis used for crops; null until the object is ready
        created_at:
          type: string
          title: Created At
          description: ISO 8601 UTC; kept when the object is replaced
        updated_at:
          type: string
          title: Updated At
        version:
          type: string
          title: Version
          description: changes on every upload of this id
        size_bytes:
          type: integer
          title: Size Bytes
          description: stored image bytes
        estimator:
          type: string
          title: Estimator
          description: estimator the object was prepared for at upload
        image_names:
          items:
            type: string
          type: array
          title: Image Names
        pose_projected_views:
          items:
            type: integer
          type: array
          title: Pose Projected Views
          description: views whose uploaded rotation deviated from a rotation by more than 1e-06 (at most
            0.02 is accepted) and was replaced by the nearest one
          default: []
        max_pose_deviation:
          type: number
          title: Max Pose Deviation
          description: 'the largest deviation of an uploaded rotation: max of |R^T R - I| and |det R -
            1|'
          default: 0.0
        loaded:
          type: boolean
          title: Loaded
          description: a prepared estimator is in this process's memory
      type: object
      required:
      - id
      - num_views
      - units
      - extent
      - up
      - created_at
      - updated_at
      - version
      - size_bytes
      - estimator
      - image_names
      - loaded
      title: ObjectInfo
    ObjectList:
      properties:
        objects:
          items:
            $ref: '#/components/schemas/ObjectInfo'
          type: array
          title: Objects
        total:
          type: integer
          title: Total
        limit:
          type: integer
          title: Limit
        offset:
          type: integer
          title: Offset
      type: object
      required:
      - objects
      - total
      - limit
      - offset
      title: ObjectList
    Pose:
      properties:
        R:
          items:
            items:
              type: number
            type: array
          type: array
          title: R
          description: 3x3 rotation
        t:
          items:
            type: number
          type: array
          title: T
          description: translation (3), object units
        quaternion_wxyz:
          items:
            type: number
          type: array
          title: Quaternion Wxyz
          description: R as a unit quaternion (w, x, y, z), w >= 0
        matrix:
          items:
            items:
              type: number
            type: array
          type: array
          title: Matrix
          description: 4x4 homogeneous [R|t; 0 0 0 1]
      type: object
      required:
      - R
      - t
      - quaternion_wxyz
      - matrix
      title: Pose
      description: Object -> camera (x_cam = R x_obj + t), OpenCV camera, the object's units.
    PoseResult:
      properties:
        object_id:
          type: string
          title: Object Id
        found:
          type: boolean
          title: Found
        score:
          type: number
          title: Score
          description: estimator confidence in [0, 1] (estimator-specific)
        pose:
          anyOf:
          - $ref: '#/components/schemas/Pose'
          - type: 'null'
          description: null when found is false
        units:
          type: string
          title: Units
        box:
          anyOf:
          - items:
              type: number
            type: array
          - type: 'null'
          title: Box
          description: '[x0, y0, x1, y1] pixels, or null'
        candidates:
          items:
            $ref: '#/components/schemas/CandidateOut'
          type: array
          title: Candidates
        timing_ms:
          additionalProperties:
            type: number
          type: object
          title: Timing Ms
          description: 'per stage: the estimator''s own stages plus queue, decode, prepare, estimate,
            overlay and request (server wall time)'
        estimator:
          type: string
          title: Estimator
        image_size:
          items:
            type: integer
          type: array
          title: Image Size
          description: '[width, height] of the query image'
        overlay_png:
          anyOf:
          - type: string
          - type: 'null'
          title: Overlay Png
          description: base64 PNG when options.overlay
      type: object
      required:
      - object_id
      - found
      - score
      - pose
      - units
      - box
      - candidates
      - timing_ms
      - estimator
      - image_size
      title: PoseResult
    Ready:
      properties:
        status:
          type: string
          enum:
          - ready
          - not ready
          title: Status
        checks:
          additionalProperties:
            type: string
          type: object
          title: Checks
          description: check -> 'ok' or the reason it failed
      type: object
      required:
      - status
      - checks
      title: Ready
    ScaleSpec:
      properties:
        view_a:
          type: string
          title: View A
          description: views[].image of the first view
        view_b:
          type: string
          title: View B
          description: views[].image of the second view
        distance:
          type: number
          exclusiveMinimum: 0.0
          title: Distance
          description: distance between the two camera centres, `units`
      additionalProperties: false
      type: object
      required:
      - view_a
      - view_b
      - distance
      title: ScaleSpec
      description: 'The scale of an unposed upload: the distance between the camera centres of two views

        (e.g. measured between two tripod positions), in the manifest''s `units`.'
    VersionInfo:
      properties:
        service:
          type: string
          title: Service
        version:
          type: string
          title: Version
        estimator:
          type: string
          title: Estimator
        estimators_available:
          items:
            type: string
          type: array
          title: Estimators Available
        models:
          anyOf:
          - additionalProperties:
              anyOf:
              - type: string
              - type: 'null'
            type: object
          - type: 'null'
          title: Models
          description: model name -> version from service/models/manifest.json; null if absent
        model_manifest_version:
          anyOf:
          - type: string
          - type: 'null'
          title: Model Manifest Version
      type: object
      required:
      - service
      - version
      - estimator
      - estimators_available
      - models
      title: VersionInfo
    ViewSpec:
      properties:
        image:
          type: string
          maxLength: 255
          minLength: 1
          title: Image
        K:
          items:
            items:
              type: number
            type: array
          type: array
          title: K
        pose:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          title: Pose
          description: 3x4 object -> camera [R|t]; leave it out in every view to have the service estimate
            the poses
      additionalProperties: false
      type: object
      required:
      - image
      - K
      title: ViewSpec
    Camera:
      additionalProperties: false
      description: JSON part `camera` of a pose request.
      properties:
        K:
          description: 3x3 pinhole intrinsics [[fx,0,cx],[0,fy,cy],[0,0,1]], pixels
          items:
            items:
              type: number
            type: array
          title: K
          type: array
      required:
      - K
      title: Camera
      type: object
    PoseOptions:
      additionalProperties: false
      description: Optional JSON part `options` of a pose request.
      properties:
        top_k:
          anyOf:
          - maximum: 64
            minimum: 1
            type: integer
          - type: 'null'
          default: null
          description: candidate poses to refine / return
          title: Top K
        stages:
          anyOf:
          - maximum: 8
            minimum: 0
            type: integer
          - type: 'null'
          default: null
          description: refinement stages (learned one)
          title: Stages
        prior_pose:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          default: null
          description: 3x4 object->camera pose of the previous frame (tracking), user units
          title: Prior Pose
        overlay:
          default: false
          description: also return a PNG with the 3D box and axes drawn
          title: Overlay
          type: boolean
      title: PoseOptions
      type: object
    FieldError:
      properties:
        field:
          description: 'where the problem is: ''manifest.views[2].K'', ''images[000003.jpg]'', ''camera.K'',
            ''path.object_id'', ''body'''
          title: Field
          type: string
        message:
          title: Message
          type: string
      required:
      - field
      - message
      title: FieldError
      type: object
    Problem:
      description: RFC 9457 problem details, plus `errors` naming each offending field.
      properties:
        type:
          description: URI identifying the problem type, urn:cas6d:problem:<slug>
          title: Type
          type: string
        title:
          title: Title
          type: string
        status:
          title: Status
          type: integer
        detail:
          title: Detail
          type: string
        instance:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: the request path
          title: Instance
        errors:
          items:
            $ref: '#/components/schemas/FieldError'
          title: Errors
          type: array
      required:
      - type
      - title
      - status
      - detail
      title: Problem
      type: object
  securitySchemes:
    APIKeyHeader:
      type: apiKey
      description: required when the server sets CAS6D_API_KEY
      in: header
      name: X-API-Key
