# buf configuration for proto/. Lint with the STANDARD rules; one exception:
# SERVICE_SUFFIX wants "FleetService", but the API's service names are radiod.v1.Fleet,
# radiod.v1.Flight, ... (short, and they read well in grpcurl and in generated clients).
version: v2
lint:
  use:
    - STANDARD
    - COMMENTS
  except:
    - SERVICE_SUFFIX
breaking:
  use:
    - FILE
