// /docs (CAPFIT_API_DOCS=1): Swagger UI on the API's own OpenAPI document. A file, not an
// inline script, so the Content-Security-Policy allows it as the server's own script; no
// validator badge (it would ask validator.swagger.io about the document).
window.ui = SwaggerUIBundle({ url: "/openapi.json", dom_id: "#swagger-ui", deepLinking: true,
                              validatorUrl: null });
